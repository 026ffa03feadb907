import os

import pytest

os.environ.setdefault("LP_NUM_THREADS", "0")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
if os.environ.get("PYTEST_XDIST_WORKER"):  # one test worker per core (pyproject's addopts): one thread each, so
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # torch's OpenMP pools do not oversubscribe the cores
    os.environ.setdefault("MKL_NUM_THREADS", "1")



@pytest.fixture(scope="session")
def models():
    """Freshly initialised (untrained) Where2Imagine predictor at 64 px and a PointNav runner factory:
    the agent's learned components, for tests of wiring rather than of training quality."""
    import torch

    from imaginenav_train.inference import Where2ImaginePredictor
    from imaginenav_train.models import build_where2imagine
    from imaginenav_train.pointnav import DEFAULT_MODEL, PointNavRunner, build_policy

    torch.set_num_threads(1)
    torch.manual_seed(0)
    # the metrics a trained checkpoint records with it (the uniform-w2i control walks its predicted distance)
    pred = Where2ImaginePredictor(build_where2imagine({}), {"input_size": 64, "val": {"val_pred_distance_m": 1.5}})

    def runner():
        torch.manual_seed(1)  # the same fresh policy each time
        return PointNavRunner(build_policy(DEFAULT_MODEL), DEFAULT_MODEL)

    return pred, runner
