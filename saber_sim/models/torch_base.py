"""Shared torch machinery for trained detectors: configs, the fit loop, batched scoring, persistence.

A torch detector is a :class:`TorchDetector` subclass that declares its architecture config and
implements three methods; everything else (seeding, batching, early stopping, resuming,
scoring, checkpoints) lives here::

    @dataclass
    class MyConfig(ModelConfig):       # window T' and radius d come from ModelConfig
        hidden: int = 32

    class My(TorchDetector):
        name = "my"
        Config = MyConfig
        train_defaults = {"lr": 1e-3, "batch_size": 64}   # the paper's values for this model

        def build(self) -> nn.Module: ...                 # from self.config
        def loss(self, module, x: WindowTensors) -> Tensor: ...    # scalar
        def errors(self, module, x: WindowTensors) -> Tensor: ...  # (B, T, N), NaN allowed

``loss`` runs in train mode for the optimiser step and in eval mode under ``no_grad`` for the
validation loss, so stochastic parts (sampling, dropout) should follow ``module.training``.
``errors`` runs in eval mode under ``no_grad``; absent vehicles are set to NaN afterwards.

Training windows are gathered batch by batch from the frames (memory stays O(batch) however
many vehicles a scene has). A checkpoint holds ``config_dict()`` (model and train configs as
plain dicts) and ``state()`` (the module's weights on CPU); both load with
``torch.load(weights_only=True)``. For resumable training, pass ``on_epoch_end`` to
:meth:`TorchDetector.fit` and save :meth:`TorchDetector.training_state` from it (for instance
``det.save(path, training=det.training_state())``); ``fit(..., resume=that_dict)`` continues
from the next epoch with the same optimiser, learning-rate schedule, RNG and early-stopping state.

The optimiser is Adam by default (the paper's Appendix A) or SGD (``TrainConfig.optimizer``), with
an optional StepLR schedule (``lr_step``, ``lr_gamma``) stepped once per epoch.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, fields
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from saber_sim.features import NEIGHBOUR_RADIUS, WINDOW, FrameTensors, WindowBatch, gather, window_starts
from saber_sim.models.base import Detector

#: ``on_epoch_end(epoch, train_loss, val_loss)``; epoch counts from 0, val_loss is None without val
EpochCallback = Callable[[int, float, float | None], None]
OPTIMIZERS = ("adam", "sgd")
KEEP = ("best", "last")


@dataclass
class ModelConfig:
    """Fields every torch model shares; subclass it with the architecture's hyperparameters."""

    window: int = WINDOW  #: T', window length [steps]
    radius: float = NEIGHBOUR_RADIUS  #: d, neighbour radius [m]


@dataclass
class TrainConfig:
    """Optimisation settings; defaults are Adam with L2 weight decay and a constant lr (Appendix A)."""

    epochs: int = 500
    lr: float = 1e-3  #: initial learning rate
    batch_size: int = 64  #: training windows per step
    weight_decay: float = 1e-6  #: L2 penalty added to the gradient (Adam and SGD alike)
    optimizer: str = "adam"  #: "adam" or "sgd"
    #: SGD momentum; 0 is plain SGD, as MAAD's ``torch.optim.SGD(params, lr)``; must be 0 for Adam
    momentum: float = 0.0
    #: StepLR: lr times ``lr_gamma`` every ``lr_step`` epochs (None: constant lr)
    lr_step: int | None = None
    lr_gamma: float = 0.1  #: StepLR decay factor (torch's default)
    #: stop after this many epochs without a better validation loss (None: run all epochs)
    patience: int | None = 50
    #: weights kept after training: "best" (lowest validation loss, else train loss) or "last" (last finished epoch)
    keep: str = "best"
    seed: int = 0
    device: str = "cpu"  #: "cpu", "cuda" or "cuda:<i>"
    num_threads: int | None = None  #: torch CPU threads, process-wide, set on construction (None: keep)
    eval_batch_size: int = 256  #: windows per scoring / validation batch
    progress: bool = True  #: tqdm bar over epochs

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if self.momentum < 0 or (self.momentum and self.optimizer != "sgd"):
            raise ValueError(
                f"momentum must be >= 0 and is for optimizer='sgd' only, got {self.momentum} with {self.optimizer!r}"
            )
        if self.keep not in KEEP:
            raise ValueError(f"keep must be one of {KEEP}, got {self.keep!r}")
        if self.lr_step is not None and self.lr_step < 1:
            raise ValueError(f"lr_step must be >= 1 epoch or None, got {self.lr_step}")
        if not 0.0 < self.lr_gamma <= 1.0:
            raise ValueError(f"lr_gamma must be in (0, 1], got {self.lr_gamma}")

    def make_optimizer(self, params: Iterable[nn.Parameter]) -> torch.optim.Optimizer:
        """The configured optimiser over ``params``."""
        if self.optimizer == "sgd":
            return torch.optim.SGD(params, lr=self.lr, momentum=self.momentum, weight_decay=self.weight_decay)
        return torch.optim.Adam(params, lr=self.lr, weight_decay=self.weight_decay)

    def make_scheduler(self, optimizer: torch.optim.Optimizer) -> torch.optim.lr_scheduler.StepLR | None:
        """The per-epoch StepLR schedule of ``optimizer``, or None for a constant lr."""
        if self.lr_step is None:
            return None
        return torch.optim.lr_scheduler.StepLR(optimizer, step_size=self.lr_step, gamma=self.lr_gamma)


@dataclass
class WindowTensors:
    """A :class:`~saber_sim.features.WindowBatch` as torch tensors on one device (same fields)."""

    X: Tensor  # (B, T, N, 2) float32 [m]
    L: Tensor  # (B, T, N, 3, 2) float32 [m]
    L_mask: Tensor  # (B, T, N, 3) bool
    R: Tensor  # (B, T, N, N, 2) float32 [m]
    R_mask: Tensor  # (B, T, N, N) bool
    C: Tensor  # (B, T, N, 2) float64 [m]
    vehicle_mask: Tensor  # (B, N) bool


def to_tensors(batch: WindowBatch, device: torch.device | str = "cpu") -> WindowTensors:
    """Copy a window batch to ``device`` (dtypes kept: float32 features, float64 positions, bool masks)."""
    return WindowTensors(
        **{
            f.name: torch.from_numpy(np.ascontiguousarray(getattr(batch, f.name))).to(device)
            for f in fields(WindowTensors)
        }
    )


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` over entries where ``mask`` (broadcast to it) is True; 0 if none."""
    m = mask.expand_as(values).to(values.dtype)
    return (values * m).sum() / m.sum().clamp_min(1.0)


def l2(a: Tensor, b: Tensor, eps: float = 0.0) -> Tensor:
    """Euclidean distance over the last axis; ``eps`` inside the root keeps the gradient finite at 0."""
    return torch.sqrt(((a - b) ** 2).sum(-1) + eps)


class TorchDetector(Detector):
    """A detector backed by an ``nn.Module``; see the module docstring for the subclass contract."""

    Config: ClassVar[type[ModelConfig]] = ModelConfig
    #: TrainConfig overrides for this model (e.g. the paper's lr and batch size)
    train_defaults: ClassVar[dict[str, Any]] = {}

    def __init__(self, config: ModelConfig | None = None, train: TrainConfig | dict[str, Any] | None = None) -> None:
        """``train``: a full TrainConfig, or a dict of overrides on :meth:`default_train_config`."""
        self.config = self.Config() if config is None else config
        if not isinstance(self.config, self.Config):
            raise TypeError(f"{type(self).__name__} needs a {self.Config.__name__}, got {type(self.config).__name__}")
        self.train_config = train if isinstance(train, TrainConfig) else self.default_train_config(**(train or {}))
        super().__init__(
            window=self.config.window, radius=self.config.radius, batch_size=self.train_config.eval_batch_size
        )
        if self.train_config.num_threads:
            torch.set_num_threads(self.train_config.num_threads)
        self.device = torch.device(self.train_config.device)
        # initial weights depend on the seed only, without disturbing the caller's global RNG
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.train_config.seed)
            self.module = self.build().to(self.device)
        self.history: list[list[float | None]] = []  #: [train_loss, val_loss] per epoch
        self._progress: _Progress | None = None

    @classmethod
    def default_train_config(cls, **overrides: Any) -> TrainConfig:
        """This model's TrainConfig: TrainConfig defaults, then ``train_defaults``, then ``overrides``."""
        return TrainConfig(**{**cls.train_defaults, **overrides})

    # -- subclass hooks -----------------------------------------------------------------
    def build(self) -> nn.Module:
        """The network for ``self.config`` (called once, under the seed)."""
        raise NotImplementedError

    def loss(self, module: nn.Module, x: WindowTensors) -> Tensor:
        """Scalar training loss of a batch; stochastic parts follow ``module.training``."""
        raise NotImplementedError

    def errors(self, module: nn.Module, x: WindowTensors) -> Tensor:
        """Per-step errors ``(B, T, N)`` [m or model units], NaN where a step has no score."""
        raise NotImplementedError

    # -- training -----------------------------------------------------------------------
    def _fit(
        self,
        train: FrameTensors,
        val: FrameTensors | None,
        on_epoch_end: EpochCallback | None = None,
        resume: dict[str, Any] | None = None,
    ) -> None:
        """Train, keeping the weights of the lowest validation loss (train loss without ``val``), or
        of the last epoch with ``TrainConfig.keep = "last"``.

        ``resume`` is a :meth:`training_state` dict; ``on_epoch_end`` runs after every epoch. A
        non-finite training loss (a diverging optimiser) ends training like early stopping, with
        a warning and a last ``history`` entry ``[nan, None]``.
        """
        cfg = self.train_config
        starts = window_starts(train, self.window)
        if len(starts) == 0:
            raise ValueError(f"{self.name}: no training windows of {self.window} steps")
        opt = cfg.make_optimizer(self.module.parameters())
        shuffle = torch.Generator().manual_seed(cfg.seed)
        torch.manual_seed(cfg.seed)  # sampling noise in the loss (reparameterisation, dropout)
        prog = _Progress(opt, cfg.make_scheduler(opt), shuffle, best_state=self._weights())
        self.history = []
        if resume is not None:
            self._resume(prog, resume)
        self._progress = prog

        last = prog.epoch if self._patience_spent(prog) else cfg.epochs
        bar = tqdm(
            range(prog.epoch, last), initial=prog.epoch, total=cfg.epochs, desc=self.name, disable=not cfg.progress
        )
        for epoch in bar:
            train_loss = self._train_epoch(train, starts, opt, shuffle)
            if not math.isfinite(train_loss):
                self.history.append([train_loss, None])
                warnings.warn(
                    f"{self.name}: non-finite training loss in epoch {epoch + 1}; training stops there "
                    f"and keeps the weights of the {'last finished' if cfg.keep == 'last' else 'best'} epoch so far",
                    RuntimeWarning,
                    stacklevel=2,
                )
                break
            if prog.scheduler is not None:
                prog.scheduler.step()
            val_loss = self.validation_loss(val) if val is not None else None
            monitored = train_loss if val_loss is None else val_loss
            if monitored < prog.best_loss:
                prog.best_loss, prog.best_state, prog.bad_epochs = monitored, self._weights(), 0
            else:
                prog.bad_epochs += 1
            if cfg.keep == "last":
                prog.best_state = self._weights()
            prog.epoch = epoch + 1
            self.history.append([train_loss, val_loss])
            bar.set_postfix(loss=f"{train_loss:.4g}", val="-" if val_loss is None else f"{val_loss:.4g}")
            if on_epoch_end is not None:
                on_epoch_end(epoch, train_loss, val_loss)
            if self._patience_spent(prog):
                break
        bar.close()
        self.module.load_state_dict(prog.best_state)

    def _patience_spent(self, prog: _Progress) -> bool:
        return self.train_config.patience is not None and prog.bad_epochs >= self.train_config.patience

    def _resume(self, prog: _Progress, resume: dict[str, Any]) -> None:
        self.module.load_state_dict(resume["state_dict"])
        prog.optimizer.load_state_dict(resume["optimizer"])
        if prog.scheduler is not None:
            prog.scheduler.load_state_dict(resume["scheduler"])
        prog.shuffle.set_state(resume["shuffle_rng"])
        torch.set_rng_state(resume["torch_rng"])
        if self.device.type == "cuda" and resume["cuda_rng"] is not None:
            torch.cuda.set_rng_state(resume["cuda_rng"], self.device)
        prog.epoch, prog.best_loss, prog.bad_epochs = resume["epoch"], resume["best_loss"], resume["bad_epochs"]
        prog.best_state = resume["best_state_dict"]
        self.history = [list(h) for h in resume["history"]]

    def _train_epoch(
        self, frames: FrameTensors, starts: np.ndarray, opt: torch.optim.Optimizer, shuffle: torch.Generator
    ) -> float:
        self.module.train()
        order = torch.randperm(len(starts), generator=shuffle).numpy()
        total, count = 0.0, 0
        for i in range(0, len(order), self.train_config.batch_size):
            s = starts[order[i : i + self.train_config.batch_size]]
            loss = self.loss(self.module, to_tensors(gather(frames, s, self.window, self.radius), self.device))
            if not torch.isfinite(loss):
                return math.nan  # diverged: _fit stops here and keeps the best weights
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * len(s)
            count += len(s)
        return total / count

    def validation_loss(self, frames: FrameTensors) -> float:
        """Mean :meth:`loss` over all windows of ``frames``, eval mode (weighted by windows per batch)."""
        starts = window_starts(frames, self.window)
        if len(starts) == 0:
            raise ValueError(f"{self.name}: no validation windows of {self.window} steps")
        self.module.eval()
        total = 0.0
        with torch.no_grad():
            for s, batch in self._batches(frames, starts):
                total += self.loss(self.module, to_tensors(batch, self.device)).item() * len(s)
        return total / len(starts)

    def training_state(self) -> dict[str, Any]:
        """Everything :meth:`fit` needs to resume after the last finished epoch (weights_only-safe)."""
        if self._progress is None:
            raise RuntimeError(f"{self.name}: no training in progress or finished; call fit() first")
        p = self._progress
        return {
            "epoch": p.epoch,
            "state_dict": self._weights(),
            "best_state_dict": p.best_state,
            "best_loss": p.best_loss,
            "bad_epochs": p.bad_epochs,
            "history": [list(h) for h in self.history],
            "optimizer": _cpu(p.optimizer.state_dict()),
            "scheduler": None if p.scheduler is None else _cpu(p.scheduler.state_dict()),
            "shuffle_rng": p.shuffle.get_state(),
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state(self.device) if self.device.type == "cuda" else None,
        }

    def _weights(self) -> dict[str, Tensor]:
        return {k: v.detach().to("cpu", copy=True) for k, v in self.module.state_dict().items()}

    # -- scoring ------------------------------------------------------------------------
    def window_errors(self, batch: WindowBatch) -> np.ndarray:
        """Per-step errors ``(B, T, N)`` from :meth:`errors`, NaN for vehicles not in the window."""
        self.module.eval()
        with torch.no_grad():
            e = self.errors(self.module, to_tensors(batch, self.device))
        e = e.detach().to("cpu", torch.float64).numpy()
        return np.where(batch.vehicle_mask[:, None, :], e, np.nan)

    # -- persistence --------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """``{"state_dict": weights on CPU}``; subclasses add plain values/tensors and call super()."""
        return {"state_dict": self._weights()}

    def load_state(self, state: dict[str, Any]) -> None:
        self.module.load_state_dict(state["state_dict"])

    def config_dict(self) -> dict[str, Any]:
        return {"model": asdict(self.config), "train": asdict(self.train_config)}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> TorchDetector:
        """Rebuild ``cls(Config(**model), TrainConfig(**train))``; a CUDA device falls back to CPU if absent."""
        train = dict(config["train"])
        if train["device"].startswith("cuda") and not torch.cuda.is_available():
            warnings.warn(
                f"{cls.name}: checkpoint trained on {train['device']}, no CUDA here: loading on cpu", stacklevel=2
            )
            train["device"] = "cpu"
        return cls(cls.Config(**config["model"]), TrainConfig(**train))


@dataclass
class _Progress:
    """Training state carried across epochs (and across a resume)."""

    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.StepLR | None  #: stepped after every epoch
    shuffle: torch.Generator
    best_state: dict[str, Tensor]
    epoch: int = 0  #: finished epochs
    best_loss: float = math.inf
    bad_epochs: int = 0  #: epochs since the best loss


def _cpu(obj: Any) -> Any:
    """A deep copy of nested dicts/lists/tuples with every tensor moved to CPU."""
    if isinstance(obj, Tensor):
        return obj.detach().to("cpu", copy=True)
    if isinstance(obj, dict):
        return {k: _cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_cpu(v) for v in obj)
    return copy.deepcopy(obj)
