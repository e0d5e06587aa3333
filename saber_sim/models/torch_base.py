"""Shared torch machinery for trained detectors: the fit loop, batched scoring, persistence.

The training settings are :class:`~saber_sim.models.train_config.TrainConfig`, the batches
:mod:`saber_sim.models.windows`; a model file holds only its network, loss and errors.

A torch detector is a :class:`TorchDetector` subclass that declares its architecture config and
implements three methods; everything else (seeding, batching, early stopping, resuming,
scoring, checkpoints) lives here::

    @dataclass
    class MyConfig(ModelConfig):       # window T' and radius d come from ModelConfig
        hidden: int = 32

    class My(TorchDetector):
        name = "my"
        Config = MyConfig
        train_defaults = {"lr": 1e-3, "batch_size": 64}   # the paper's values for this model ("paper")
        extra_recipes = {"fast": {"lr": 1e-2, "cosine": True}}   # optional further named recipes

        def build(self) -> nn.Module: ...                 # from self.config
        def loss(self, module, x: WindowTensors) -> Tensor: ...    # scalar
        def errors(self, module, x: WindowTensors) -> Tensor: ...  # (B, T, N), NaN allowed

``loss`` runs in train mode for the optimiser step and in eval mode under ``no_grad`` for the
validation loss, so stochastic parts (sampling, dropout) should follow ``module.training``.
``errors`` runs in eval mode under ``no_grad``; absent vehicles are set to NaN afterwards.

Training and validation windows are precomputed once per fit as tensors on the device when they
fit in ``TrainConfig.window_cache_mb`` (a batch is then an index into them, no per-batch gather);
otherwise they are gathered batch by batch from the frames (memory stays O(batch) however many
vehicles a scene has). A checkpoint holds ``config_dict()`` (model and train configs as
plain dicts) and ``state()`` (the module's weights on CPU); both load with
``torch.load(weights_only=True)``. For resumable training, pass ``on_epoch_end`` to
:meth:`TorchDetector.fit` and save :meth:`TorchDetector.training_state` from it (for instance
``det.save(path, training=det.training_state())``); ``fit(..., resume=that_dict)`` continues
from the next epoch with the same optimiser, learning-rate schedule, RNG and early-stopping state.

The optimiser is Adam by default (the paper's Appendix A), AdamW or SGD (``TrainConfig.optimizer``),
with an optional schedule stepped once per epoch: StepLR (``lr_step``, ``lr_gamma``), or a linear
warm-up (``warmup_epochs``) and a cosine decay (``cosine``); optional gradient clipping
(``grad_clip``) and denormal flushing (``flush_denormal``: trained weights produce denormal floats,
which slow CPU arithmetic several-fold). A model's named recipes (:meth:`TorchDetector.recipes`:
"paper", the published settings in ``train_defaults``, and any ``extra_recipes``) are sets of
TrainConfig overrides, and a recipe may also set Config fields (``recipe_configs``: the input
scaling, say) of a detector built without a config; ``TrainConfig.recipe`` records which one a
run started from, and the checkpoint's config what it set.
"""

from __future__ import annotations

import contextlib
import copy
import math
import warnings
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from saber_sim.features import FrameTensors, WindowBatch, window_starts
from saber_sim.models.base import Detector
from saber_sim.models.train_config import (
    ModelConfig,
    TrainConfig,
    flushed_denormals,
    is_finite_number,
    is_integer,
    torch_device,
    torch_threads,
)
from saber_sim.models.windows import WindowSource, WindowTensors, to_tensors
from saber_sim.util.errors import UserError

#: ``on_epoch_end(epoch, train_loss, val_loss)``; epoch counts from 0, val_loss is None without val
EpochCallback = Callable[[int, float, float | None], None]


class TorchDetector(Detector):
    """A detector backed by an ``nn.Module``; see the module docstring for the subclass contract."""

    fitted = True

    Config: ClassVar[type[ModelConfig]] = ModelConfig
    #: TrainConfig overrides of this model's published recipe, "paper" (e.g. the paper's lr and batch size)
    train_defaults: ClassVar[dict[str, Any]] = {}
    #: further named recipes, each a full set of TrainConfig overrides (like ``train_defaults``)
    extra_recipes: ClassVar[dict[str, dict[str, Any]]] = {}
    default_recipe: ClassVar[str] = "paper"  #: the recipe a new detector trains with unless told otherwise
    #: Config overrides that a named recipe brings besides its TrainConfig (its input scaling, say)
    recipe_configs: ClassVar[dict[str, dict[str, Any]]] = {}

    def __init__(self, config: ModelConfig | None = None, train: TrainConfig | dict[str, Any] | None = None) -> None:
        """``train``: a full TrainConfig, or a dict of overrides on :meth:`default_train_config`; without a
        ``config``, the Config defaults with the recipe's :attr:`recipe_configs` overrides."""
        self.train_config = train if isinstance(train, TrainConfig) else self.default_train_config(**(train or {}))
        if config is None:
            config = self.Config(**self.recipe_configs.get(self.train_config.recipe, {}))
        self.config = config
        if not isinstance(self.config, self.Config):
            raise TypeError(f"{type(self).__name__} needs a {self.Config.__name__}, got {type(self.config).__name__}")
        window, radius = self.config.window, self.config.radius
        if not (is_integer(window) and window >= 2 and is_finite_number(radius) and radius > 0):
            raise UserError(f"window must be an integer >= 2 [steps], radius a number > 0 [m]; got {window}, {radius}")
        super().__init__(
            window=self.config.window, radius=self.config.radius, batch_size=self.train_config.eval_batch_size
        )
        self.device = torch_device(self.train_config.device)
        # initial weights depend on the seed only, without disturbing the caller's global RNG
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.train_config.seed)
            self.module = self.build().to(self.device)
        self.history: list[list[float | None]] = []  #: [train_loss, val_loss] per epoch
        self._progress: _Progress | None = None
        self._sources: list[WindowSource] = []  #: windows precomputed for the fit in progress

    @classmethod
    def recipes(cls) -> dict[str, dict[str, Any]]:
        """Name -> TrainConfig overrides of every training recipe of this model ("paper" first)."""
        return {"paper": cls.train_defaults, **cls.extra_recipes}

    @classmethod
    def default_train_config(cls, recipe: str | None = None, **overrides: Any) -> TrainConfig:
        """This model's TrainConfig: TrainConfig defaults, then ``recipe``'s (default: ``default_recipe``), then
        ``overrides``."""
        name = cls.default_recipe if recipe is None else recipe
        recipes = cls.recipes()
        if name not in recipes:
            raise UserError(f"{cls.name} has no training recipe {name!r}; its recipes: {', '.join(recipes)}")
        return TrainConfig(**{**recipes[name], **overrides, "recipe": name})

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
        """Train, keeping the weights of the lowest validation loss (train loss without ``val``), or with
        ``keep="last"`` those of the last epoch.

        ``resume`` is a :meth:`training_state` dict; ``on_epoch_end`` runs after every epoch. A
        non-finite training or validation loss (a diverging optimiser) ends training like early
        stopping, with a warning and a last ``history`` entry ``[nan, None]`` (or ``[loss, nan]``);
        in the first epoch, before any epoch has finished, it is a :class:`UserError` instead.
        """
        cfg = self.train_config
        starts = window_starts(train, self.window)
        if len(starts) == 0:
            raise UserError(
                f"{self.name}: no training windows of {self.window} steps: the train split is empty or its "
                "episodes are shorter; generate a dataset with more or longer train episodes"
            )
        opt = cfg.make_optimizer(self.module.parameters())
        shuffle = torch.Generator().manual_seed(cfg.seed)
        # the loss's sampling noise (reparameterisation, dropout) draws from torch's global generator,
        # seeded here and restored afterwards, so a caller's own random state is left as it was
        with torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
            torch.manual_seed(cfg.seed)
            prog = _Progress(opt, cfg.make_scheduler(opt), shuffle, best_state=self._weights())
            self.history = []
            if resume is not None:
                self._resume(prog, resume)
            self._progress = prog
            with flushed_denormals(cfg.flush_denormal), torch_threads(cfg.num_threads):
                self._sources = [self._source(train, starts, cfg.window_cache_mb)]
                if val is not None:
                    self._sources.append(self._source(val, window_starts(val, self.window), cfg.window_cache_mb))
                try:
                    self._run_epochs(prog, train, val, starts, on_epoch_end)
                finally:
                    self._sources = []
        self.module.load_state_dict(prog.best_state)
        if val is not None:
            with flushed_denormals(cfg.flush_denormal), torch_threads(cfg.num_threads):
                self.check_fit(val)

    def check_fit(self, val: FrameTensors) -> None:
        """Runs after a fit with a validation split, on the kept weights: a subclass warns here about what
        the validation loss alone does not show (default: nothing)."""

    def _run_epochs(
        self,
        prog: _Progress,
        train: FrameTensors,
        val: FrameTensors | None,
        starts: np.ndarray,
        on_epoch_end: EpochCallback | None,
    ) -> None:
        """The epochs left, up to a non-finite loss or spent patience."""
        cfg, opt, shuffle = self.train_config, prog.optimizer, prog.shuffle
        last = prog.epoch if self._patience_spent(prog) else cfg.epochs
        bar = tqdm(
            range(prog.epoch, last), initial=prog.epoch, total=cfg.epochs, desc=self.name, disable=not cfg.progress
        )
        for epoch in bar:
            train_loss = self._train_epoch(train, starts, opt, shuffle)
            val_loss = None
            if math.isfinite(train_loss):
                if prog.scheduler is not None:
                    prog.scheduler.step()
                val_loss = self.validation_loss(val) if val is not None else None
            if not math.isfinite(train_loss) or (val_loss is not None and not math.isfinite(val_loss)):
                self._diverged(prog, epoch, train_loss, val_loss)
                break
            monitored = train_loss if val_loss is None else val_loss
            better = monitored < prog.best_loss
            if better:
                prog.best_loss, prog.bad_epochs = monitored, 0
            else:
                prog.bad_epochs += 1
            if better or cfg.keep == "last":  # best_state holds the weights training keeps
                prog.best_state = self._weights()
            prog.epoch = epoch + 1
            self.history.append([train_loss, val_loss])
            bar.set_postfix(loss=f"{train_loss:.4g}", val="-" if val_loss is None else f"{val_loss:.4g}")
            if on_epoch_end is not None:
                on_epoch_end(epoch, train_loss, val_loss)
            if self._patience_spent(prog):
                break
        bar.close()

    def _diverged(self, prog: _Progress, epoch: int, train_loss: float, val_loss: float | None) -> None:
        """A non-finite loss: an error before any finished epoch, else a stop that keeps the weights ``keep`` names."""
        which = "training" if not math.isfinite(train_loss) else "validation"
        if prog.epoch == 0:
            raise UserError(
                f"{self.name}: non-finite {which} loss in the first epoch, so nothing was trained; check the "
                f"dataset for extreme values or lower the learning rate (lr={self.train_config.lr:g})"
            )
        self.history.append([train_loss, val_loss])
        kept = "last finished" if self.train_config.keep == "last" else "best"
        warnings.warn(
            f"{self.name}: non-finite {which} loss in epoch {epoch + 1}; training stops there "
            f"and keeps the weights of the {kept} epoch so far",
            RuntimeWarning,
            stacklevel=3,
        )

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

    def _source(self, frames: FrameTensors, starts: np.ndarray, cache_mb: float = 0.0) -> WindowSource:
        """The windows ``starts`` of ``frames``: the ones :meth:`_fit` precomputed, else gathered per batch."""
        for source in self._sources:
            if source.frames is frames and np.array_equal(source.starts, starts):
                return source
        return WindowSource(frames, starts, self.window, self.radius, self.device, cache_mb)

    def _train_epoch(
        self, frames: FrameTensors, starts: np.ndarray, opt: torch.optim.Optimizer, shuffle: torch.Generator
    ) -> float:
        cfg = self.train_config
        source = self._source(frames, starts)
        self.module.train()
        order = torch.randperm(len(starts), generator=shuffle).numpy()
        total = 0.0
        for i in range(0, len(order), cfg.batch_size):
            index = order[i : i + cfg.batch_size]
            loss = self.loss(self.module, source.batch(index))
            if not torch.isfinite(loss):
                return math.nan  # diverged: _fit stops here and keeps the best weights
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip is not None:
                nn.utils.clip_grad_norm_(self.module.parameters(), cfg.grad_clip)
            opt.step()
            total += loss.item() * len(index)
        return total / len(order)

    def validation_loss(self, frames: FrameTensors) -> float:
        """Mean :meth:`loss` over all windows of ``frames``, eval mode (weighted by windows per batch)."""
        return self._window_means(frames, lambda x: {"loss": self.loss(self.module, x)})["loss"]

    def loss_terms(self, module: nn.Module, x: WindowTensors) -> dict[str, Tensor]:
        """The named, unweighted terms of :meth:`loss` for a batch (a model without terms: the loss alone)."""
        return {"loss": self.loss(module, x)}

    def validation_terms(self, frames: FrameTensors) -> dict[str, float]:
        """Mean of each of :meth:`loss_terms` over all windows of ``frames``, eval mode: which term a
        validation loss comes from."""
        return self._window_means(frames, lambda x: self.loss_terms(self.module, x))

    def _window_means(
        self, frames: FrameTensors, terms: Callable[[WindowTensors], dict[str, Tensor]]
    ) -> dict[str, float]:
        starts = window_starts(frames, self.window)
        if len(starts) == 0:
            raise UserError(
                f"{self.name}: no validation windows of {self.window} steps: the val split is empty or its "
                "episodes are shorter; generate a dataset with --val-episodes > 0"
            )
        source = self._source(frames, starts)
        self.module.eval()
        totals: dict[str, float] = {}
        with torch.no_grad():
            for i in range(0, len(starts), self.eval_batch_size):
                index = np.arange(i, min(i + self.eval_batch_size, len(starts)))
                for name, value in terms(source.batch(index)).items():
                    totals[name] = totals.get(name, 0.0) + value.item() * len(index)
        return {name: total / len(starts) for name, total in totals.items()}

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
        with self.scoring():
            e = self.errors(self.module, to_tensors(batch, self.device))
        e = e.detach().to("cpu", torch.float64).numpy()
        return np.where(batch.vehicle_mask[:, None, :], e, np.nan)

    @contextlib.contextmanager
    def scoring(self) -> Iterator[None]:
        """The module in eval mode, without gradients, with the run's denormal and thread settings."""
        self.module.eval()
        with (
            torch.no_grad(),
            flushed_denormals(self.train_config.flush_denormal),
            torch_threads(self.train_config.num_threads),
        ):
            yield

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
    scheduler: torch.optim.lr_scheduler.LRScheduler | None  #: stepped after every epoch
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
