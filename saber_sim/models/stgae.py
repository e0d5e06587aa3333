"""STGAE and STGAE-KDE, MAAD's graph baselines (Wiederer et al., CoRL 2021, ``models/stgae.py``).

Input per window: each agent's per-step displacements ``X`` (B, T, N, 2) [m]. Per step, agents
form a graph with edge weights ``1 / ||dp_h - dp_k||`` [1/m], self-loops, normalised as
``D^-1/2 A D^-1/2``. The network is one ST-GCN layer (2 -> 5 channels, temporal kernel 3),
then 5 Conv2d 3x3 layers with the T steps as channels over a (5 features x N agents) image;
its output per (step, agent) parameterises a bivariate Gaussian over the displacement
(mu_x, mu_y, log sigma_x, log sigma_y, atanh rho). Training minimises the Gaussian NLL of the
observed displacement (capped at ``MAX_NLL`` per entry, as MAAD's loss), averaged over present
(step, agent) entries per window, then over windows.

- :class:`STGAE` (reconstruction): 20 displacement sequences are sampled from the predicted
  Gaussians; each is integrated from the window's start position and scored by its position
  error per step [m] (MAAD's framewise ADE). As in MAAD's evaluation, the offline score of a
  (frame, agent) is the max over the 20 samples of the error averaged over the windows that
  contain the frame (sample k of every window first, then the worst sample); a single window
  (:meth:`window_errors`, the causal score) is the max over its 20 samples.
- :class:`STGAEKDE` (one class): the ST-GCN output per (step, agent) of the training windows is
  a 5-d latent code; a Gaussian KDE (bandwidth 0.04419) over those codes scores a code by its
  negative log density.

Where the code departs from MAAD's: the KDE is evaluated exactly (:class:`GaussianKDE`), not
by scikit-learn's tree bounds, which are inexact far from the data; the time-as-channels
reshape is a ``permute`` (MAAD used ``.view``, which scrambles axes, in the network and for the
KDE codes); windows are batched
(128 per forward, BatchNorm over the batch; MAAD ran one window at a time and accumulated 128
losses); agent slots are padded, so absent agents are zeroed after the ST-GCN layer (the
decoder's 3x3 convs mix neighbouring agent slots) and masked out of the loss and the codes;
a window's first displacement is the observed one (MAAD sets it to zero); BatchNorm running
statistics are recomputed on the train windows after every epoch
(:meth:`STGAE.recalibrate_batchnorm`), so the validation loss, the kept best weights and the
final model are the same eval-mode network; the weights of the lowest validation loss are kept
(MAAD keeps the last epoch's). MAAD's code
normalises the adjacency with networkx's ``normalized_laplacian_matrix``, i.e.
``I - D^-1/2 A D^-1/2``; the default here is ``D^-1/2 A D^-1/2`` as specified for this
project (``STGAENetConfig.laplacian`` switches to MAAD's operator).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from saber_sim.features import FrameTensors, scatter_window_scores, window_starts
from saber_sim.models.torch_base import ModelConfig, TorchDetector, TrainConfig, WindowTensors, to_tensors

#: smallest displacement difference that gets an edge weight 1/||dp_h - dp_k|| [m]
MIN_EDGE_DISTANCE = 1e-6
#: channels of the ST-GCN output and of the decoder: (mu_x, mu_y, log sigma_x, log sigma_y, atanh rho)
GAUSSIAN_PARAMS = 5
#: largest |rho| of the bivariate Gaussian, keeps 1 - rho^2 away from zero
MAX_CORRELATION = 1.0 - 1e-6
#: cap of the training NLL per (step, agent) [nats]: MAAD's loss clamps the density at 1e-20, so an
#: entry beyond it adds a constant and no gradient (without it, SGD at lr 0.01 diverges on outliers)
MAX_NLL = -math.log(1e-20)


def relative_adjacency(X: Tensor, present: Tensor, laplacian: bool = False) -> Tensor:
    """Per-step normalised adjacency ``D^-1/2 (A + I) D^-1/2`` ``(B, T, N, N)``.

    ``X`` (B, T, N, 2) displacements [m], ``present`` (B, N) bool. Between two present agents
    ``A_hk = 1 / ||dp_h - dp_k||`` [1/m] (0 when the displacements coincide, as in MAAD);
    absent agents keep only their self-loop, so they are disconnected. ``laplacian``: return
    ``I`` minus that, the normalised Laplacian MAAD's code (networkx) computes.
    """
    dist = torch.linalg.vector_norm(X[:, :, :, None, :] - X[:, :, None, :, :], dim=-1)
    weight = torch.where(dist < MIN_EDGE_DISTANCE, 0.0, 1.0 / dist.clamp_min(MIN_EDGE_DISTANCE))
    n = X.shape[2]
    eye = torch.eye(n, dtype=torch.bool, device=X.device)
    pair = present[:, None, :, None] & present[:, None, None, :] & ~eye
    A = torch.where(pair, weight, 0.0) + eye.to(X.dtype)
    d = A.sum(-1).rsqrt()  # >= 1 thanks to the self-loop
    A = d[..., :, None] * A * d[..., None, :]
    return eye.to(X.dtype) - A if laplacian else A


class STGCNLayer(nn.Module):
    """Graph conv (1x1 conv, then the per-step adjacency), BatchNorm, PReLU, temporal conv,
    BatchNorm, plus a 1x1-conv residual; PReLU on the sum. ``(B, C_in, T, N) -> (B, C_out, T, N)``."""

    def __init__(self, in_channels: int, out_channels: int, temporal_kernel: int) -> None:
        super().__init__()
        if temporal_kernel % 2 != 1:
            raise ValueError(f"temporal_kernel must be odd, got {temporal_kernel}")
        self.graph = nn.Conv2d(in_channels, out_channels, kernel_size=1)
        self.temporal = nn.Sequential(
            nn.BatchNorm2d(out_channels),
            nn.PReLU(),
            nn.Conv2d(out_channels, out_channels, (temporal_kernel, 1), padding=(temporal_kernel // 2, 0)),
            nn.BatchNorm2d(out_channels),
        )
        self.residual = (
            nn.Identity()
            if in_channels == out_channels
            else nn.Sequential(nn.Conv2d(in_channels, out_channels, kernel_size=1), nn.BatchNorm2d(out_channels))
        )
        self.out = nn.PReLU()

    def forward(self, x: Tensor, A: Tensor) -> Tensor:
        h = torch.einsum("bctv,btvw->bctw", self.graph(x), A)
        return self.out(self.temporal(h) + self.residual(x))


class STGAENet(nn.Module):
    """One ST-GCN layer (2 -> 5 channels), then ``n_cnn`` 3x3 convs with time as channels.

    The decoder convs see a (feature, agent) image per step channel: the first and the
    last are plain, the ones between add a residual; all but the last end in a PReLU.
    """

    def __init__(self, window: int, temporal_kernel: int = 3, n_cnn: int = 5, laplacian: bool = False) -> None:
        super().__init__()
        self.laplacian = laplacian
        if n_cnn < 2:
            raise ValueError(f"n_cnn must be >= 2 (first and output conv), got {n_cnn}")
        self.stgcn = STGCNLayer(2, GAUSSIAN_PARAMS, temporal_kernel)
        self.convs = nn.ModuleList(nn.Conv2d(window, window, 3, padding=1) for _ in range(n_cnn))
        self.prelus = nn.ModuleList(nn.PReLU() for _ in range(n_cnn - 1))

    def encode(self, X: Tensor, present: Tensor) -> Tensor:
        """Latent codes ``(B, T, N, 5)``: the ST-GCN output of displacements ``X`` (B, T, N, 2) [m]
        with ``present`` (B, N); absent agents are zero."""
        h = self.stgcn(X.permute(0, 3, 1, 2), relative_adjacency(X, present, self.laplacian)).permute(0, 2, 3, 1)
        return h * present[:, None, :, None].to(h.dtype)

    def forward(self, X: Tensor, present: Tensor) -> tuple[Tensor, Tensor]:
        """Gaussian parameters and latent codes, both ``(B, T, N, 5)``."""
        latent = self.encode(X, present)
        v = latent.permute(0, 1, 3, 2)  # (B, T, 5, N): time as channels
        v = self.prelus[0](self.convs[0](v))
        for conv, prelu in zip(self.convs[1:-1], self.prelus[1:]):
            v = prelu(conv(v)) + v
        return self.convs[-1](v).permute(0, 1, 3, 2), latent


def _correlation(params: Tensor) -> Tensor:
    """rho = tanh(atanh rho), kept inside (-1, 1) by ``MAX_CORRELATION``."""
    return torch.tanh(params[..., 4]).clamp(-MAX_CORRELATION, MAX_CORRELATION)


def bivariate_nll(params: Tensor, target: Tensor) -> Tensor:
    """Negative log-density [nats] of ``target`` (..., 2) [m] under ``params`` (..., 5).

    ``params`` = (mu_x, mu_y, log sigma_x, log sigma_y, atanh rho), means in [m].
    """
    log_s = params[..., 2:4]
    d = (target - params[..., :2]) / log_s.exp()
    rho = _correlation(params)
    one_minus = 1.0 - rho**2
    z = d[..., 0] ** 2 + d[..., 1] ** 2 - 2.0 * rho * d[..., 0] * d[..., 1]
    return math.log(2.0 * math.pi) + log_s.sum(-1) + 0.5 * one_minus.log() + z / (2.0 * one_minus)


def sample_bivariate(params: Tensor, n_samples: int, generator: torch.Generator | None = None) -> Tensor:
    """``n_samples`` draws ``(K, ...)`` from the Gaussians ``params`` (..., 5) [m] (Cholesky)."""
    eps = torch.randn((n_samples, *params.shape[:-1], 2), generator=generator, dtype=params.dtype, device=params.device)
    s = params[..., 2:4].exp()
    rho = _correlation(params)
    dx = s[..., 0] * eps[..., 0]
    dy = s[..., 1] * (rho * eps[..., 0] + (1.0 - rho**2).sqrt() * eps[..., 1])
    return params[..., :2] + torch.stack([dx, dy], dim=-1)


def position_errors(displacements: Tensor, X: Tensor) -> Tensor:
    """L2 error [m] of positions rebuilt from ``displacements`` (..., T, N, 2) against the observed ``X``.

    Both trajectories start at the position before the window's first step, so the error at
    step t is ``||sum_{s<=t} (dp_hat_s - dp_s)||`` (MAAD's framewise ADE). Output (..., T, N).
    """
    return torch.linalg.vector_norm(torch.cumsum(displacements - X, dim=-3), dim=-1)


# -- detectors ------------------------------------------------------------------------------
@dataclass
class STGAENetConfig(ModelConfig):
    """MAAD's ``config_stgae_train.yaml`` architecture. Channel widths MAAD fixes implicitly:
    ST-GCN 2 -> 5 -> 5 (graph 1x1 conv, temporal conv, 1x1-conv residual), decoder convs
    T -> T channels on a (5, N) image, padding 1."""

    temporal_kernel: int = 3  #: ST-GCN temporal kernel [steps]
    n_cnn: int = 5  #: decoder Conv2d 3x3 layers
    #: graph operator: False ``D^-1/2 A D^-1/2`` (as specified); True ``I - D^-1/2 A D^-1/2`` (MAAD's code)
    laplacian: bool = False


@dataclass
class STGAEConfig(STGAENetConfig):
    #: displacement sequences drawn per window at test time, from ``TrainConfig.seed`` anew at
    #: every scoring call (offline scores are reproducible for a given ``eval_batch_size``)
    n_samples: int = 20


@dataclass
class STGAEKDEConfig(STGAENetConfig):
    bandwidth: float = 0.04419  #: Gaussian KDE bandwidth [latent units]


class GaussianKDE:
    """Gaussian kernel density estimate, evaluated exactly over every training point.

    The same estimator as scikit-learn's ``KernelDensity(kernel="gaussian")``, which MAAD used,
    but without its tree bounds: those misestimate the log density of points far from the
    data (scikit-learn issues #7492 and #27186; measured here up to 59 nats off on STGAE
    codes), which is exactly where an anomaly score lives. Identical points are held
    once with their count as weight, which leaves the density unchanged.
    """

    #: query x training-point pairs per chunk of the distance matrix (float64: 32 MiB)
    PAIRS_PER_CHUNK = 1 << 22

    def __init__(self, bandwidth: float) -> None:
        if bandwidth <= 0:
            raise ValueError(f"bandwidth must be > 0, got {bandwidth}")
        self.bandwidth = bandwidth
        self.points_: Tensor | None = None  #: (M', d) float64 distinct training points
        self.log_weights_: Tensor | None = None  #: (M',) log counts
        self.log_norm_: float = 0.0

    def fit(self, points: np.ndarray) -> GaussianKDE:
        """Fit on ``points`` (M, d)."""
        unique, counts = np.unique(np.asarray(points, np.float64), axis=0, return_counts=True)
        self.points_ = torch.from_numpy(unique)
        self.log_weights_ = torch.from_numpy(np.log(counts.astype(np.float64)))
        d = unique.shape[1]
        self.log_norm_ = math.log(counts.sum()) + d / 2 * math.log(2 * math.pi * self.bandwidth**2)
        return self

    def score_samples(self, queries: np.ndarray) -> np.ndarray:
        """Log density at each row of ``queries`` (Q, d) -> (Q,)."""
        if self.points_ is None:
            raise RuntimeError("GaussianKDE: call fit() first")
        # overlapping windows repeat codes: evaluate each distinct query once
        unique, inverse = np.unique(np.asarray(queries, np.float64), axis=0, return_inverse=True)
        chunk = max(1, self.PAIRS_PER_CHUNK // len(self.points_))
        scale = -0.5 / self.bandwidth**2
        out = [
            torch.logsumexp(torch.cdist(q, self.points_).square() * scale + self.log_weights_, dim=1)
            for q in torch.from_numpy(unique).split(chunk)
        ]
        log_density = torch.cat(out).numpy() - self.log_norm_
        return log_density[inverse.reshape(-1)]


class _STGAEBase(TorchDetector):
    """Shared network and NLL training; subclasses define the score."""

    #: MAAD's ``config_stgae_train.yaml``: plain SGD (no momentum, no weight decay), lr 0.01 decayed
    #: by StepLR(150 epochs, gamma 0.2), 250 epochs, 128 windows per step, no early stopping
    train_defaults = {
        "epochs": 250,
        "lr": 0.01,
        "batch_size": 128,
        "weight_decay": 0.0,
        "patience": None,
        "optimizer": "sgd",
        "momentum": 0.0,
        "lr_step": 150,
        "lr_gamma": 0.2,
    }

    def build(self) -> nn.Module:
        return STGAENet(self.config.window, self.config.temporal_kernel, self.config.n_cnn, self.config.laplacian)

    def _train_epoch(
        self, frames: FrameTensors, starts: np.ndarray, opt: torch.optim.Optimizer, shuffle: torch.Generator
    ) -> float:
        """One epoch of TorchDetector's loop, then :meth:`recalibrate_batchnorm` on the train windows."""
        loss = super()._train_epoch(frames, starts, opt, shuffle)
        self.recalibrate_batchnorm(frames)
        return loss

    def recalibrate_batchnorm(self, frames: FrameTensors) -> None:
        """Recompute every BatchNorm's running statistics with the current weights over all windows
        of ``frames`` (an equal-weight average of batch statistics); training outputs are unchanged.

        The displacement channels have a large mean next to a tiny spread (~5 m vs ~0.05 m a
        step), so running averages that lag the last optimiser steps by a fraction of that
        spread put eval-mode outputs many sigmas off, and an eval-mode validation loss with
        them would rank epochs by that lag. Recalibrating after each epoch (one forward pass
        over the train windows, no gradients) gives the eval-mode network that would be
        deployed at that epoch; the alternative, a train-mode (batch statistics) validation
        loss, would score a network that is never deployed and hide shifts of a validation
        batch's own statistics.
        """
        norms = [m for m in self.module.modules() if isinstance(m, nn.BatchNorm2d)]
        momenta = [m.momentum for m in norms]
        for m in norms:
            m.reset_running_stats()
            m.momentum = None
        self.module.train()
        with torch.no_grad():
            for _, batch in self._batches(frames, window_starts(frames, self.window)):
                x = to_tensors(batch, self.device)
                self.module(x.X, x.vehicle_mask)
        for m, momentum in zip(norms, momenta):
            m.momentum = momentum
        self.module.eval()

    def loss(self, module: nn.Module, x: WindowTensors) -> Tensor:
        """Bivariate NLL [nats], capped at ``MAX_NLL``: mean over present (step, agent) per window, then windows."""
        params, _ = module(x.X, x.vehicle_mask)
        nll = bivariate_nll(params, x.X).clamp(max=MAX_NLL)
        m = x.vehicle_mask[:, None, :].expand_as(nll).to(nll.dtype)
        return ((nll * m).sum((1, 2)) / m.sum((1, 2)).clamp_min(1.0)).mean()


class STGAE(_STGAEBase):
    """STGAE scored by the position error of sampled reconstructions (see the module docstring)."""

    name = "stgae"
    Config = STGAEConfig

    def _generator(self) -> torch.Generator:
        return torch.Generator(device=self.device).manual_seed(self.train_config.seed)

    def sample_errors(self, module: nn.Module, x: WindowTensors, generator: torch.Generator) -> Tensor:
        """Position errors [m] of ``n_samples`` sampled reconstructions, ``(K, B, T, N)``."""
        params, _ = module(x.X, x.vehicle_mask)
        return position_errors(sample_bivariate(params, self.config.n_samples, generator), x.X)

    def errors(self, module: nn.Module, x: WindowTensors) -> Tensor:
        """Worst of the samples per (step, agent) [m]: MAAD's rule for a single window."""
        return self.sample_errors(module, x, self._generator()).amax(0)

    def score_vehicles(self, frames: FrameTensors) -> np.ndarray:
        """Offline score ``(F, N)`` [m]: per sample, mean over windows; then max over samples.

        Holds the (W, T, N, K) float32 per-sample errors of all windows at once.
        """
        starts = window_starts(frames, self.window)
        K, N = self.config.n_samples, frames.n_slots
        per_sample = np.full((len(starts), self.window, N, K), np.nan, np.float32)
        generator = self._generator()
        self.module.eval()
        with torch.no_grad():
            for i, (s, batch) in enumerate(self._batches(frames, starts)):
                e = self.sample_errors(self.module, to_tensors(batch, self.device), generator)
                e = e.permute(1, 2, 3, 0).cpu().numpy()
                j = i * self.eval_batch_size
                per_sample[j : j + len(s)] = np.where(batch.vehicle_mask[:, None, :, None], e, np.nan)
        mean = scatter_window_scores(frames, starts, per_sample.reshape(len(starts), self.window, N * K))
        return mean.reshape(len(frames), N, K).max(-1)


class STGAEKDE(_STGAEBase):
    """STGAE's ST-GCN codes scored by a Gaussian KDE of the training codes (one class)."""

    name = "stgae-kde"
    Config = STGAEKDEConfig

    def __init__(self, config: STGAEKDEConfig | None = None, train: TrainConfig | dict[str, Any] | None = None) -> None:
        super().__init__(config, train)
        self.train_codes_: Tensor | None = None  #: (M, 5) float32 latent codes of the train set
        self.kde_: GaussianKDE | None = None
        self.kde_fit_seconds_: float | None = None  #: wall time of the last KDE fit [s]

    @property
    def n_train_codes(self) -> int:
        """Codes in the KDE: (step, agent) pairs of the training windows (it sums over the distinct ones)."""
        return 0 if self.train_codes_ is None else len(self.train_codes_)

    def _fit(self, train: FrameTensors, val: FrameTensors | None, **loop: Any) -> None:
        """Train the STGAE as :class:`STGAE`, then fit the KDE on the codes of every train window."""
        super()._fit(train, val, **loop)
        self.fit_kde(torch.from_numpy(self.latent_codes(train)))

    def fit_kde(self, codes: Tensor) -> None:
        """Fit the KDE on ``codes`` (M, 5) and keep them for :meth:`state`; times the fit."""
        start = time.perf_counter()
        self.kde_ = GaussianKDE(self.config.bandwidth).fit(codes.double().numpy())
        self.kde_fit_seconds_ = time.perf_counter() - start
        self.train_codes_ = codes

    def latent_codes(self, frames: FrameTensors) -> np.ndarray:
        """Codes ``(M, 5)`` of the present (step, agent) pairs of every window of ``frames``."""
        starts = window_starts(frames, self.window)
        parts = [np.zeros((0, GAUSSIAN_PARAMS), np.float32)]
        self.module.eval()
        with torch.no_grad():
            for _, batch in self._batches(frames, starts):
                codes, _ = _present_codes(self.module, to_tensors(batch, self.device))
                parts.append(codes.cpu().numpy())
        return np.concatenate(parts)

    def score_codes(self, codes: np.ndarray) -> np.ndarray:
        """Negative log density under the KDE of codes ``(M, 5)`` -> ``(M,)`` (the timed scoring step)."""
        if self.kde_ is None:
            raise RuntimeError(f"{self.name}: the KDE is not fitted; call fit() or load a checkpoint")
        return -self.kde_.score_samples(codes)

    def errors(self, module: nn.Module, x: WindowTensors) -> Tensor:
        """KDE score per (step, agent) ``(B, T, N)``; NaN for absent agents."""
        codes, mask = _present_codes(module, x)
        out = torch.full(mask.shape, math.nan, dtype=torch.float64)
        if len(codes):
            out[mask.cpu()] = torch.from_numpy(self.score_codes(codes.cpu().numpy()))
        return out

    def state(self) -> dict[str, Any]:
        """The network's weights, plus the train codes once the KDE is fitted (not yet in a
        checkpoint written between training epochs)."""
        codes = {} if self.train_codes_ is None else {"train_codes": self.train_codes_}
        return {**super().state(), **codes}

    def load_state(self, state: dict[str, Any]) -> None:
        super().load_state(state)
        if "train_codes" in state:
            self.fit_kde(state["train_codes"])


def _present_codes(module: STGAENet, x: WindowTensors) -> tuple[Tensor, Tensor]:
    """Latent codes of the present (step, agent) pairs ``(M, 5)`` and their mask ``(B, T, N)``."""
    codes = module.encode(x.X, x.vehicle_mask)
    mask = x.vehicle_mask[:, None, :].expand(codes.shape[:3])
    return codes[mask], mask
