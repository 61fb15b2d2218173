import pytest
import torch

from tpm_torch import Acquisition


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def paper_acq():
    """The paper's grid: dx 0.25 mm, 120 points from 0.25 mm; dt 0.1 ms, 150 samples."""
    return Acquisition.paper()


def kv(G0, tau, dtype=torch.float64):
    return {
        "G0": torch.as_tensor(G0, dtype=dtype).reshape(-1),
        "tau": torch.as_tensor(tau, dtype=dtype).reshape(-1),
    }
