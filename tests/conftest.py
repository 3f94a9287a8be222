import os

import pytest

# Test tensors are tiny: one intra-op thread is faster than two and immune to OpenMP
# spin-waiting when the two cores are busy with other processes.
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(autouse=True, scope="session")
def _torch_threads():
    try:
        import torch
    except ImportError:
        yield
        return
    torch.set_num_threads(1)
    yield
