"""Run folders and training-loop plumbing shared by the Where2Imagine and PointNav trainers.

A run folder ``RUN/`` holds:

* ``config.json`` - every resolved option, data digest, command line, seed, toolkit version,
  and ``status`` (``running`` until the run finishes, then ``complete``);
* ``metrics.csv`` - one row per finished epoch (appended; rows of epochs a resumed run redoes
  are dropped first, so a resumed run's file equals an uninterrupted one's);
* ``state/state.pt`` - everything ``--resume`` needs (model, optimizer, scheduler, AMP scaler,
  RNG states, epoch, step, trainer extras), replaced atomically after every epoch and loaded
  with ``torch.load(weights_only=True)`` (tensors and plain containers only);
* ``card.json`` (written when the run completes), ``events.out.tfevents.*`` under ``tb/`` when
  tensorboard is importable, checkpoints and plots written by the trainer.

Distributed training: ``torchrun --nproc-per-node N imaginenav train ...`` sets ``WORLD_SIZE`` /
``RANK`` / ``LOCAL_RANK``; :func:`ddp_setup` joins the group (NCCL on CUDA, gloo on CPU). Only the
main rank writes into the run folder.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import random
import shutil
import uuid
from pathlib import Path

import numpy as np

from imaginenav_data.errors import UserError, first_line

STATE_DIR = "state"
STATE_FILE = "state.pt"
DEVICES = ("auto", "cpu", "cuda", "mps")


# ----------------------------------------------------------------------------------- seeds/devices


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators (CPU and every CUDA device)."""
    import torch

    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


def resolve_device(name: str = "auto", option: str = "--device"):
    """``torch.device`` for auto|cpu|cuda|mps (auto: CUDA, else MPS, else CPU).

    Under torchrun on CUDA the device is ``cuda:LOCAL_RANK``. An unknown name or a device this
    machine lacks is a :class:`UserError`.
    """
    import torch

    name = (name or "auto").strip().lower()
    if name not in DEVICES and not name.startswith("cuda:"):
        raise UserError(f"{option}: unknown device {name!r} (choose auto, cpu, cuda or mps)")
    has_mps = bool(getattr(torch.backends, "mps", None)) and torch.backends.mps.is_available()
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "mps" if has_mps else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise UserError(f"{option}: {name} is not available on this machine (no CUDA device; use cpu or auto)")
        if name == "cuda":
            local = int(os.environ.get("LOCAL_RANK", "0"))
            return torch.device("cuda", local % torch.cuda.device_count())
        idx = name.split(":", 1)[1]
        if not idx.isdigit() or int(idx) >= torch.cuda.device_count():
            raise UserError(f"{option}: {name} does not exist ({torch.cuda.device_count()} CUDA devices)")
        return torch.device(name)
    if name == "mps":
        if not has_mps:
            raise UserError(f"{option}: mps is not available on this machine (use cpu or auto)")
        return torch.device("mps")
    return torch.device("cpu")


# ------------------------------------------------------------------------------------------- DDP


def world() -> tuple[int, int, int]:
    """(rank, world_size, local_rank) from torchrun's environment (0, 1, 0 without it)."""
    return (int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1")),
            int(os.environ.get("LOCAL_RANK", "0")))


def ddp_setup(device=None) -> tuple[int, int]:
    """Join the process group when run under torchrun; returns (rank, world_size).

    Backend: NCCL when ``device`` is CUDA, gloo otherwise. Without torchrun (WORLD_SIZE unset
    or 1) nothing happens.
    """
    import torch.distributed as dist

    rank, size, _ = world()
    if size > 1 and not dist.is_initialized():
        backend = "nccl" if device is not None and getattr(device, "type", str(device)) == "cuda" else "gloo"
        if backend == "nccl":
            import torch

            torch.cuda.set_device(device)
        dist.init_process_group(backend=backend)
    return rank, size


def ddp_active() -> bool:
    import torch.distributed as dist

    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def ddp_cleanup() -> None:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def is_main() -> bool:
    """True on rank 0 (and in a plain single-process run)."""
    return world()[0] == 0


def all_reduce_mean(value):
    """Mean over ranks of a float or tensor (the value itself outside DDP)."""
    if not ddp_active():
        return value
    import torch
    import torch.distributed as dist

    t = value.detach().clone() if isinstance(value, torch.Tensor) else torch.tensor(float(value), dtype=torch.float64)
    dev_t = t.to(_comm_device(), dtype=torch.float64)
    dist.all_reduce(dev_t, op=dist.ReduceOp.SUM)
    dev_t /= dist.get_world_size()
    return dev_t.to(t.device) if isinstance(value, torch.Tensor) else float(dev_t.item())


def all_reduce_sum(t):
    """Sum over ranks of a tensor (float64 on return; the tensor itself outside DDP)."""
    import torch

    t = t.detach().to(torch.float64)
    if not ddp_active():
        return t
    import torch.distributed as dist

    dev_t = t.to(_comm_device())
    dist.all_reduce(dev_t, op=dist.ReduceOp.SUM)
    return dev_t.cpu()


def barrier() -> None:
    if ddp_active():
        import torch.distributed as dist

        dist.barrier()


def broadcast_object(obj):
    """Rank 0's ``obj`` on every rank (itself outside DDP)."""
    if not ddp_active():
        return obj
    import torch.distributed as dist

    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def _comm_device():
    import torch
    import torch.distributed as dist

    return torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else torch.device("cpu")


def make_sampler(n_or_dataset, *, shuffle: bool, seed: int, drop_last: bool):
    """A ``DistributedSampler`` over this rank's share (rank 0 of 1 outside DDP).

    The order of an epoch depends only on (seed, epoch) - call ``sampler.set_epoch(e)`` - so a
    resumed run, a run with more loader workers and an N-process run with per-rank batch B/N
    all see the same global batches as one process with batch B.
    """
    from torch.utils.data import DistributedSampler

    rank, size, _ = world()
    ds = n_or_dataset if hasattr(n_or_dataset, "__len__") else range(int(n_or_dataset))
    return DistributedSampler(ds, num_replicas=size, rank=rank, shuffle=shuffle, seed=seed, drop_last=drop_last)


def shard(n: int) -> range:
    """This rank's contiguous share of ``range(n)`` for evaluation (no padding, no duplicates)."""
    rank, size, _ = world()
    lo, hi = n * rank // size, n * (rank + 1) // size
    return range(lo, hi)


# ---------------------------------------------------------------------------------------- progress


def progress_bar(total: int, desc: str, *, unit: str = "samples", enabled: bool | None = None, leave: bool = True):
    """tqdm bar counting samples (rate = samples/s, ETA), shown on the main rank only.

    Update with ``bar.update(n)`` and ``bar.set_postfix(loss=...)``.
    """
    from tqdm.auto import tqdm

    if enabled is None:
        enabled = is_main()
    return tqdm(total=total, desc=desc, unit=unit, unit_scale=False, dynamic_ncols=True, leave=leave,
                disable=not enabled, mininterval=0.5, smoothing=0.1)


# ---------------------------------------------------------------------------------------- run dir


def _rng_state() -> dict:
    import torch

    py = random.getstate()
    npst = np.random.get_state()
    st = {
        "python": [int(py[0]), [int(v) for v in py[1]], py[2]],
        "numpy": {"keys": torch.from_numpy(np.asarray(npst[1], dtype=np.int64)), "pos": int(npst[2]),
                  "has_gauss": int(npst[3]), "cached": float(npst[4])},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: dict) -> None:
    import torch

    py = st["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = st["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    torch.set_rng_state(st["torch"])
    if "cuda" in st and torch.cuda.is_available():
        with contextlib.suppress(Exception):
            torch.cuda.set_rng_state_all(st["cuda"])


class RunDir:
    """The run folder of one training.

    ``RunDir(out, overwrite=False, resume=False)``:

    * new run: ``out`` must not exist (or ``overwrite``); nothing is touched until
      :meth:`start` - call it once every input has been checked, so a bad input never
      deletes an old run;
    * ``resume=True``: ``out`` must be a run folder with ``config.json`` and a saved state.

    Only the main rank writes (``self.writer`` is False on other ranks).
    """

    def __init__(self, out, *, overwrite: bool = False, resume: bool = False, option: str = "--out"):
        self.path = Path(out)
        self.overwrite = overwrite
        self.resume = resume
        self.writer = is_main()
        self._tb = None
        p = self.path
        if resume:
            if not p.is_dir():
                raise UserError(f"{p}: no such run folder to resume")
            if not (p / "config.json").is_file():
                raise UserError(f"{p}: not a run folder (no config.json)")
            if not self.state_path.is_file():
                raise UserError(f"{p}: nothing to resume (no {STATE_DIR}/{STATE_FILE}: "
                                "the run stopped before its first epoch ended)")
        else:
            from imaginenav_data.cards import check_output_not_input  # noqa: F401 (callers check inputs)

            if p.exists() and not p.is_dir():
                raise UserError(f"{p}: is a file, not a folder ({option} is a run folder)")
            if p.exists() and not overwrite:
                raise UserError(f"{p}: output already exists "
                                f"(pass --overwrite to replace it, or --resume {p} to continue it)")

    @property
    def state_path(self) -> Path:
        return self.path / STATE_DIR / STATE_FILE

    def read_config(self) -> dict:
        try:
            return json.loads((self.path / "config.json").read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise UserError(f"{self.path / 'config.json'}: unreadable run config ({first_line(exc)})") from None

    def start(self, config: dict) -> None:
        """Create (or, with overwrite, replace) the folder and write ``config.json`` (status running).

        On resume: keeps the folder and marks the config running again.
        """
        if not self.writer:
            return
        from imaginenav_data.cards import _prepare_parent, write_json

        if not self.resume:
            if self.path.exists():
                old = self.path.with_name(f".{self.path.name}.old-{uuid.uuid4().hex[:8]}")
                os.replace(self.path, old)
                shutil.rmtree(old, ignore_errors=True)
            _prepare_parent(self.path)
            self.path.mkdir()
        config = dict(config, status="running")
        write_json(self.path / "config.json", config)

    def finish(self, config: dict, card: dict) -> None:
        if not self.writer:
            return
        from imaginenav_data.cards import write_json

        write_json(self.path / "card.json", card)
        write_json(self.path / "config.json", dict(config, status="complete"))
        self.close()

    # metrics -----------------------------------------------------------------------------------
    def append_metrics(self, row: dict) -> None:
        """Append one epoch's row to ``metrics.csv`` (header from the first row)."""
        if not self.writer:
            return
        f = self.path / "metrics.csv"
        new = not f.exists() or f.stat().st_size == 0
        if not new:  # a run resumed by a release that records other columns: rewrite under the new header
            with open(f, newline="") as fh:
                header = next(csv.reader(fh), [])
            if header != list(row):
                old = self.read_metrics()
                names = list(row) + [k for k in header if k not in row]
                from imaginenav_data.cards import atomic_output_file

                with atomic_output_file(f) as tmp, open(tmp, "w", newline="") as fh:
                    w = csv.DictWriter(fh, fieldnames=names, restval="")
                    w.writeheader()
                    for r in old:
                        w.writerow({k: _fmt(v) for k, v in r.items()})
                with open(f, newline="") as fh:
                    header = next(csv.reader(fh), [])
                row = {k: row.get(k, "") for k in header}
        with open(f, "a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(row))
            if new:
                w.writeheader()
            w.writerow({k: _fmt(v) for k, v in row.items()})
            fh.flush()
            os.fsync(fh.fileno())
        tb = self.tensorboard()
        if tb is not None:
            step = int(row.get("epoch", 0))
            for k, v in row.items():
                if k != "epoch" and isinstance(v, (int, float)) and not isinstance(v, bool):
                    tb.add_scalar(k, v, step)
            tb.flush()

    def read_metrics(self) -> list[dict]:
        f = self.path / "metrics.csv"
        if not f.exists():
            return []
        with open(f, newline="") as fh:
            return [{k: _parse(v) for k, v in r.items()} for r in csv.DictReader(fh)]

    def truncate_metrics(self, last_epoch: int) -> None:
        """Drop rows after ``last_epoch`` (a resumed run redoes those epochs)."""
        if not self.writer:
            return
        f = self.path / "metrics.csv"
        if not f.exists():
            return
        text = f.read_text().splitlines(keepends=True)
        if not text:
            return
        rows = list(csv.DictReader(io.StringIO("".join(text))))
        keep = [text[0]] + [line for line, r in zip(text[1:], rows) if int(float(r["epoch"])) <= last_epoch]
        from imaginenav_data.cards import atomic_output_file

        with atomic_output_file(f) as tmp:
            tmp.write_text("".join(keep))

    def tensorboard(self):
        """A TensorBoard ``SummaryWriter`` on ``RUN/tb`` when tensorboard is importable, else None."""
        if not self.writer:
            return None
        if self._tb is None:
            try:
                import tensorboard  # noqa: F401
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                self._tb = False
            else:
                self._tb = SummaryWriter(log_dir=str(self.path / "tb"))
        return self._tb or None

    def close(self) -> None:
        if self._tb:
            self._tb.close()
        self._tb = None

    # state -------------------------------------------------------------------------------------
    def save_state(self, *, model, optimizer, scheduler=None, scaler=None, epoch: int, step: int,
                   extra: dict | None = None) -> None:
        """Atomically replace ``state/state.pt`` (main rank only)."""
        if not self.writer:
            return
        import torch

        from imaginenav_train.checkpoints import unwrap

        st = {
            "format": "imaginenav-train-state/1",
            "epoch": int(epoch),
            "step": int(step),
            "model": {k: v.detach().cpu() for k, v in unwrap(model).state_dict().items()},
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict() if scheduler is not None else None,
            "scaler": scaler.state_dict() if scaler is not None and scaler.is_enabled() else None,
            "rng": _rng_state(),
            "extra": extra or {},
        }
        d = self.path / STATE_DIR
        d.mkdir(exist_ok=True)
        tmp = d / f".{STATE_FILE}.{uuid.uuid4().hex[:8]}.tmp"
        try:
            with open(tmp, "wb") as fh:
                torch.save(st, fh)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.state_path)
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

    def load_state(self, *, model, optimizer, scheduler=None, scaler=None, device="cpu") -> dict:
        """Restore what :meth:`save_state` wrote; returns ``{"epoch", "step", "extra"}``."""
        import torch

        from imaginenav_train.checkpoints import unwrap

        f = self.state_path
        try:
            st = torch.load(f, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise UserError(f"{f}: missing (nothing to resume)") from None
        except Exception as exc:  # noqa: BLE001 - truncated zip, unpickling refused, ...
            raise UserError(f"{f}: unreadable training state ({first_line(exc)})") from None
        if not isinstance(st, dict) or st.get("format") != "imaginenav-train-state/1":
            raise UserError(f"{f}: not an imaginenav training state")
        try:
            unwrap(model).load_state_dict(st["model"])
            optimizer.load_state_dict(st["optimizer"])
            if scheduler is not None and st["scheduler"] is not None:
                scheduler.load_state_dict(st["scheduler"])
            if scaler is not None and st["scaler"] is not None:
                scaler.load_state_dict(st["scaler"])
        except (RuntimeError, KeyError, ValueError) as exc:
            raise UserError(f"{f}: does not fit this run's model/optimizer ({first_line(exc)})") from None
        _set_rng_state(st["rng"])
        return {"epoch": int(st["epoch"]), "step": int(st["step"]), "extra": st.get("extra") or {}}


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.8g}"
    return v


def _parse(v: str):
    try:
        f = float(v)
    except (TypeError, ValueError):
        return v
    return int(f) if f.is_integer() and "." not in v and "e" not in v.lower() else f
