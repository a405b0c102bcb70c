import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover
    pass

try:  # CI explores a fixed set of hypothesis examples (reproducible); local runs explore new ones
    from hypothesis import settings

    settings.register_profile("ci", derandomize=True, print_blob=True)
    if os.environ.get("CI"):
        settings.load_profile("ci")
except ImportError:  # pragma: no cover
    pass


try:  # a test that ends inside a --compile run (a failure) must not leave dynamo's guards off
    import pytest

    @pytest.fixture(autouse=True)
    def _dynamo_guards_back_on():
        yield
        if "sac_common" in sys.modules:
            sys.modules["sac_common"].end_compiled()
except ImportError:  # pragma: no cover
    pass
