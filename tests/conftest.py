import os

import pytest

os.environ.setdefault("LP_NUM_THREADS", "0")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
if os.environ.get("PYTEST_XDIST_WORKER"):  # one test worker per core (pyproject's addopts): one thread each, so
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # torch's OpenMP pools do not oversubscribe the cores
    os.environ.setdefault("MKL_NUM_THREADS", "1")


def pytest_configure(config):
    """The suite's own split cache (imaginenav_eval.evaluation.selection), shared by its workers and removed
    at the end: tests neither read nor fill the user's ~/.cache/imaginenav."""
    if os.environ.get("PYTEST_XDIST_WORKER") or "IMAGINENAV_CACHE" in os.environ:
        return  # a worker inherits the controller's
    import tempfile

    config._imaginenav_cache = tempfile.mkdtemp(prefix="imaginenav-test-cache-")
    os.environ["IMAGINENAV_CACHE"] = config._imaginenav_cache


def pytest_unconfigure(config):
    path = getattr(config, "_imaginenav_cache", None)
    if path:
        import shutil

        shutil.rmtree(path, ignore_errors=True)
        os.environ.pop("IMAGINENAV_CACHE", None)


def pytest_collection_modifyitems(config, items):
    """The tests marked ``long`` (minutes each) go first: a worker that starts one near the end of the
    suite holds the end while the other idles, since a running test cannot be stolen."""
    items.sort(key=lambda item: item.get_closest_marker("long") is None)  # stable: the rest keep their order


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
