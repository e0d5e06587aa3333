"""SABeR-VAE (Section 3.2-3.3 of the paper) and its ablations, one configurable network.

Per vehicle, per step t of a window (vehicles folded into the batch axis throughout):

1. vehicle-vehicle attention: query ``f_Q(X_t)``, keys/values ``f_K, f_V(R_t^(i,j))`` over the
   vehicles j within ``d`` (the vehicle itself always counts) -> ``p_VV_t``;
2. lane-vehicle attention: query ``f_Q(X_t)``, keys/values from the 3 lane nodes ``L_t``,
   impermissible nodes masked -> ``p_LV_t`` (zero when no node is permissible);
3. ``h_t = GRU(h_{t-1}, f_e(p_VV_t))``; ``mu_t = f_mu(h_t)``, ``sigma_t = softplus(f_sigma(h_t))``;
4. propagation to t+1, by tridiagonal Koopman matrices from ``f_aux(mu_t, p_LV_t)`` and
   ``f_aux(sigma_t, p_LV_t)`` (or, in ablations, an MLP or an LSTM);
5. one shared decoder: ``X_hat_t = f_dec(z_t)`` (reconstruction), ``X_hat_{t+1} = f_dec(z_{t+1})``
   (prediction); z is a reparameterised sample in training and the mean otherwise.

Both attentions have 8 heads, scaled by sqrt(head size), no output projection (the paper's
equations; f_e and f_aux follow). Inputs are divided by fixed constants of the config:
displacements by ``x_scale``, lane offsets by ``lane_scale``, neighbour offsets by ``radius``;
the decoder predicts scaled displacements and errors are reported in metres.

Loss (per window, over observed vehicles only): mean over steps of the Euclidean norm
``||X^+ - X_hat^+||_2`` (prediction, steps 1..T'-1) plus the same on ``X^-`` (reconstruction,
steps 0..T'-2), in scaled units, as the paper writes it (norm, not squared), plus
``beta1 * KL(propagated)`` and ``beta2 * KL(current)``, each KL summed over latent dimensions.
Score: the one-step prediction error ``||X_{t+1} - X_hat_{t+1}||_2`` [m]; step 0 is NaN.
Online, :class:`SaberStepScorer` scores the last step of one window per step, reusing the
previous window's embeddings; offline, the consecutive windows of a recording that hold the same
vehicles share each step's embedding and lane features (:meth:`SaberDetector.starts_errors`,
:meth:`SaberDetector.causal_vehicle_scores`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from saber_sim.features import (
    FrameTensors,
    WindowBatch,
    gather,
    shared_window_runs,
    window_starts,
)
from saber_sim.models.torch_base import TorchDetector
from saber_sim.models.train_config import ModelConfig
from saber_sim.models.windows import WindowTensors, l2, masked_mean, to_tensors

MIN_SIGMA = 1e-4  #: floor of every latent standard deviation [scaled units]
PROPAGATIONS = ("koopman", "mlp", "lstm")


@dataclass
class SaberConfig(ModelConfig):
    """Architecture of the SABeR family; defaults are SABeR-VAE's (Appendix A).

    ``embed_size`` is the GRU encoder embedding size (f_e output and GRU hidden size; also the
    hidden width of f_mu, f_sigma, f_dec and the propagators); ``attention_size`` is D, the
    total over ``heads`` (also the hidden width of the attention MLPs).
    """

    embed_size: int = 32
    latent_size: int = 2  #: j
    attention_size: int = 32  #: D
    heads: int = 8
    beta1: float = 1e-6  #: weight of KL(propagated distribution)
    beta2: float = 1e-6  #: weight of KL(current distribution)
    vv_attention: bool = True  #: False: f_e embeds X_t directly (RAE-Pred)
    lane_attention: bool = True  #: False: propagation sees no p_LV
    variational: bool = True  #: False: z = mu, no sigma, no KL (autoencoder)
    propagation: str = "koopman"  #: "koopman", "mlp" (deterministic only) or "lstm"
    score_samples: int = 0  #: 0: score with z = mu; K > 0: mean error over K samples of z
    x_scale: float = 5.0  #: displacement scale [m]
    lane_scale: float = 10.0  #: lane-node offset scale [m]; neighbour offsets use radius

    def __post_init__(self) -> None:
        if self.propagation not in PROPAGATIONS:
            raise ValueError(f"propagation must be one of {PROPAGATIONS}, got {self.propagation!r}")
        if self.propagation == "mlp" and self.variational:
            raise ValueError("the MLP propagation is deterministic: set variational=False")
        if self.attention_size % self.heads:
            raise ValueError(f"attention_size {self.attention_size} is not a multiple of heads {self.heads}")
        if self.score_samples < 0 or (self.score_samples and not self.variational):
            raise ValueError("score_samples must be 0, or > 0 for a variational model")


@dataclass
class SaberVAEConfig(SaberConfig):
    """SABeR-VAE: both attentions, Koopman propagation, variational (Appendix A values)."""

    embed_size: int = 32
    latent_size: int = 2
    attention_size: int = 32


@dataclass
class SaberAEConfig(SaberConfig):
    """SABeR-AE: SABeR-VAE with a deterministic latent (z = mu, no KL)."""

    embed_size: int = 64
    latent_size: int = 64
    attention_size: int = 64
    variational: bool = False


@dataclass
class AttLSTMVAEConfig(SaberConfig):
    """Att-LSTM-VAE: the Koopman step replaced by an LSTM over (mu_t, sigma_t, p_LV_t)."""

    propagation: str = "lstm"


@dataclass
class VVRAEConfig(SaberConfig):
    """VV-RAE: vehicle attention only; deterministic, latent propagated by an MLP of mu_t alone."""

    lane_attention: bool = False
    variational: bool = False
    propagation: str = "mlp"


@dataclass
class RAEPredConfig(SaberConfig):
    """RAE-Pred: no attention (GRU over f_e(X_t)); deterministic MLP propagation of mu_t."""

    embed_size: int = 64
    vv_attention: bool = False
    lane_attention: bool = False
    variational: bool = False
    propagation: str = "mlp"


def mlp(n_in: int, hidden: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, n_out))


def masked_attention(q: Tensor, k: Tensor, v: Tensor, mask: Tensor, heads: int) -> Tensor:
    """Multi-head scaled dot-product attention of one query over M keys per leading index.

    q ``(..., D)``, k and v ``(..., M, D)``, mask ``(..., M)`` -> ``(..., D)``. Masked scores are
    the most negative float (exactly -inf's weights wherever a key is valid) and masked weights
    are zeroed, so a query with no valid key gets a zero output instead of NaN.
    """
    dh = q.shape[-1] // heads
    q = q.unflatten(-1, (heads, dh))
    k = k.unflatten(-1, (heads, dh))
    v = v.unflatten(-1, (heads, dh))
    m = mask[..., None]  # (..., M, 1) over heads
    # broadcast products rather than einsum: M is small (3 lane nodes, a few vehicles)
    scores = (q.unsqueeze(-3) * k).sum(-1) / math.sqrt(dh)  # (..., M, H)
    w = torch.softmax(scores.masked_fill(~m, torch.finfo(scores.dtype).min), dim=-2) * m
    return (w.unsqueeze(-1) * v).sum(-3).flatten(-2)


class Attention(nn.Module):
    """MLP query of a vehicle's displacement, MLP keys/values of M 2-D offsets, masked."""

    def __init__(self, size: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.f_q, self.f_k, self.f_v = mlp(2, size, size), mlp(2, size, size), mlp(2, size, size)

    def forward(self, x: Tensor, offsets: Tensor, mask: Tensor) -> Tensor:
        return masked_attention(self.f_q(x), self.f_k(offsets), self.f_v(offsets), mask, self.heads)


def tridiagonal(entries: Tensor, j: int) -> Tensor:
    """``(..., 3j-2)`` -> ``(..., j, j)``: main diagonal, then super-, then sub-diagonal."""
    main, sup, sub = entries[..., :j], entries[..., j : 2 * j - 1], entries[..., 2 * j - 1 :]
    return torch.diag_embed(main) + torch.diag_embed(sup, offset=1) + torch.diag_embed(sub, offset=-1)


def tridiagonal_matvec(entries: Tensor, x: Tensor) -> Tensor:
    """``tridiagonal(entries, j) @ x`` for ``x`` ``(..., j)`` in O(j), without the dense matrix."""
    j = x.shape[-1]
    main, sup, sub = entries[..., :j], entries[..., j : 2 * j - 1], entries[..., 2 * j - 1 :]
    out = main * x
    if j > 1:
        out = out + F.pad(sup * x[..., 1:], (0, 1)) + F.pad(sub * x[..., :-1], (1, 0))
    return out


def _with(state: Tensor, cond: Tensor | None) -> Tensor:
    return state if cond is None else torch.cat([state, cond], dim=-1)


class KoopmanPropagation(nn.Module):
    """``mu' = K_mu mu + mu``, ``sigma' = |K_sigma sigma + sigma|`` (floored at MIN_SIGMA).

    ``K = tridiagonal(f_aux(state, p_LV))``. The absolute value keeps sigma positive while
    equal to the paper's update wherever that is already positive.
    """

    def __init__(self, j: int, cond: int, hidden: int, variational: bool) -> None:
        super().__init__()
        self.j = j
        self.aux_mu = mlp(j + cond, hidden, 3 * j - 2)
        self.aux_sigma = mlp(j + cond, hidden, 3 * j - 2) if variational else None

    def matrices(self, aux: nn.Module, state: Tensor, cond: Tensor | None) -> Tensor:
        """Koopman matrices ``(..., j, j)`` of ``aux`` (``self.aux_mu`` or ``self.aux_sigma``), for inspection."""
        return tridiagonal(aux(_with(state, cond)), self.j)

    def _step(self, aux: nn.Module, state: Tensor, cond: Tensor | None) -> Tensor:
        return tridiagonal_matvec(aux(_with(state, cond)), state) + state

    def forward(self, mu: Tensor, sigma: Tensor | None, cond: Tensor | None) -> tuple[Tensor, Tensor | None]:
        mu_next = self._step(self.aux_mu, mu, cond)
        if sigma is None:
            return mu_next, None
        return mu_next, self._step(self.aux_sigma, sigma, cond).abs().clamp_min(MIN_SIGMA)


class MLPPropagation(nn.Module):
    """Deterministic residual step ``mu' = mu + MLP(mu[, p_LV])``."""

    def __init__(self, j: int, cond: int, hidden: int) -> None:
        super().__init__()
        self.f = mlp(j + cond, hidden, j)

    def forward(self, mu: Tensor, sigma: Tensor | None, cond: Tensor | None) -> tuple[Tensor, None]:
        return mu + self.f(_with(mu, cond)), None


class LSTMPropagation(nn.Module):
    """Recurrent decoder in latent space: an LSTM over ``(mu_t[, sigma_t][, p_LV_t])``, t = 0..

    ``mu_{t+1} = mu_t + W_mu h_t``, ``sigma_{t+1} = softplus(W_sigma h_t) + MIN_SIGMA``; causal in t.
    """

    def __init__(self, j: int, cond: int, hidden: int, variational: bool) -> None:
        super().__init__()
        self.lstm = nn.LSTM(j * (2 if variational else 1) + cond, hidden, batch_first=True)
        self.head_mu = nn.Linear(hidden, j)
        self.head_sigma = nn.Linear(hidden, j) if variational else None

    def forward(self, mu: Tensor, sigma: Tensor | None, cond: Tensor | None) -> tuple[Tensor, Tensor | None]:
        x = _with(mu if sigma is None else torch.cat([mu, sigma], -1), cond)  # (B, N, T, .)
        h, _ = self.lstm(x.flatten(0, 1))
        h = h.unflatten(0, x.shape[:2])
        if sigma is None:
            return mu + self.head_mu(h), None
        return mu + self.head_mu(h), F.softplus(self.head_sigma(h)) + MIN_SIGMA


@dataclass
class SaberOutput:
    """Network outputs in (B, N, T, .) layout, scaled units; ``*_next[t]`` is about step t+1."""

    mu: Tensor  # (B, N, T, j)
    sigma: Tensor | None
    mu_next: Tensor  # (B, N, T-1, j)
    sigma_next: Tensor | None
    x_rec: Tensor  # (B, N, T, 2)
    x_pred: Tensor  # (B, N, T-1, 2)


class SaberNet(nn.Module):
    """The SABeR network for any :class:`SaberConfig` (see the module docstring)."""

    def __init__(self, cfg: SaberConfig) -> None:
        super().__init__()
        self.cfg = cfg
        E, j, D = cfg.embed_size, cfg.latent_size, cfg.attention_size
        self.vv = Attention(D, cfg.heads) if cfg.vv_attention else None
        self.lv = Attention(D, cfg.heads) if cfg.lane_attention else None
        self.f_e = mlp(D if cfg.vv_attention else 2, E, E)
        self.gru = nn.GRU(E, E, batch_first=True)
        self.f_mu = mlp(E, E, j)
        self.f_sigma = mlp(E, E, j) if cfg.variational else None
        cond = D if cfg.lane_attention else 0
        if cfg.propagation == "koopman":
            self.propagate = KoopmanPropagation(j, cond, E, cfg.variational)
        elif cfg.propagation == "lstm":
            self.propagate = LSTMPropagation(j, cond, E, cfg.variational)
        else:
            self.propagate = MLPPropagation(j, cond, E)
        self.f_dec = mlp(j, E, 2)

    def embed(self, x: WindowTensors, steps: slice = slice(None)) -> Tensor:
        """GRU inputs ``f_e(p_VV_t)`` ``(B, N, S, E)`` of the window steps ``steps``."""
        cfg = self.cfg
        X = x.X[:, steps].transpose(1, 2) / cfg.x_scale  # (B, N, S, 2)
        if self.vv is None:
            return self.f_e(X)
        N = X.shape[1]
        self_key = torch.eye(N, dtype=torch.bool, device=X.device)
        R = x.R[:, steps].permute(0, 2, 1, 3, 4) / cfg.radius  # (B, N, S, N, 2)
        return self.f_e(self.vv(X, R, x.R_mask[:, steps].permute(0, 2, 1, 3) | self_key[:, None, :]))

    def recur(self, e: Tensor) -> Tensor:
        """GRU states ``h`` ``(B, N, S, E)`` of embeddings ``(B, N, S, E)``, from a zero state."""
        h, _ = self.gru(e.flatten(0, 1))
        return h.unflatten(0, e.shape[:2])

    def lane_features(self, x: WindowTensors, steps: slice = slice(None)) -> Tensor | None:
        """``p_LV`` ``(B, N, S, D)`` of the window steps ``steps``; None without lane attention."""
        if self.lv is None:
            return None
        X = x.X[:, steps].transpose(1, 2) / self.cfg.x_scale
        return self.lv(X, x.L[:, steps].transpose(1, 2) / self.cfg.lane_scale, x.L_mask[:, steps].transpose(1, 2))

    def latents(self, h: Tensor) -> tuple[Tensor, Tensor | None]:
        """``mu, sigma`` of GRU states (sigma None for a deterministic model)."""
        sigma = F.softplus(self.f_sigma(h)) + MIN_SIGMA if self.f_sigma is not None else None
        return self.f_mu(h), sigma

    def encode(self, x: WindowTensors) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """Current latents ``mu, sigma`` ``(B, N, T, j)`` and lane features ``p_LV`` ``(B, N, T, D)``."""
        mu, sigma = self.latents(self.recur(self.embed(x)))
        return mu, sigma, self.lane_features(x)

    def predict_last(self, e: Tensor, p_lv: Tensor | None) -> Tensor:
        """The mean prediction ``(B, N, 2)`` [scaled] of the step after ``e``, GRU inputs ``(B, N, S, E)``, from
        ``p_LV`` ``(B, N, 1, D)`` of its last step (None without lane attention): the score's part of
        :meth:`forward` for a window's last step. Not for the LSTM propagation, which runs over every step."""
        mu_next, _ = self.propagate(self.f_mu(self.recur(e)[:, :, -1:]), None, p_lv)
        return self.f_dec(mu_next[:, :, -1])

    def forward(self, x: WindowTensors, sample: bool = False) -> SaberOutput:
        """``sample``: decode reparameterised samples instead of the means."""
        mu, sigma, p_lv = self.encode(x)
        mu_next, sigma_next = self.propagate(_head(mu), _head(sigma), _head(p_lv))
        draw = sample and sigma is not None
        z = mu + torch.randn_like(mu) * sigma if draw else mu
        z_next = mu_next + torch.randn_like(mu_next) * sigma_next if draw else mu_next
        return SaberOutput(mu, sigma, mu_next, sigma_next, self.f_dec(z), self.f_dec(z_next))


def _windows(steps: Tensor, T: int) -> Tensor:
    """The windows of ``T`` consecutive steps of one span ``(1, N, S, D)``: ``(S - T + 1, N, T, D)``."""
    return steps[0].unfold(1, T, 1).permute(1, 0, 3, 2)


def _head(t: Tensor | None) -> Tensor | None:
    """All steps but the last (the last has no successor in the window)."""
    return None if t is None else t[:, :, :-1]


def kl_standard_normal(mu: Tensor, sigma: Tensor) -> Tensor:
    """KL(N(mu, sigma^2) || N(0, I)) summed over the last axis."""
    return 0.5 * (sigma**2 + mu**2 - 1.0 - 2.0 * torch.log(sigma)).sum(-1)


#: the fast recipe (measured lever by lever in ``benchmarks/recipe.py``): the paper's architecture and loss,
#: trained with a 20x larger peak lr (Adam 1e-3) after a 2-epoch warm-up, a cosine decay over a fixed 40
#: epochs, gradient clipping, 32 windows per batch, precomputed windows and denormals flushed. It keeps the
#: last epoch's weights: at this lr, the epoch of the lowest validation loss can be a passing state that
#: reconstructs better and predicts (and so detects) worse than where the annealed schedule ends
FAST_RECIPE = {
    "epochs": 40,
    "lr": 1e-3,
    "batch_size": 32,
    "warmup_epochs": 2,
    "cosine": True,
    "grad_clip": 1.0,
    "patience": None,
    "keep": "last",
    "flush_denormal": True,
}


class SaberDetector(TorchDetector):
    """Shared training loss and score of the SABeR family; subclasses only pick a config and the paper's
    training settings (their "paper" recipe); every member trains with the fast recipe by default."""

    Config = SaberConfig
    #: the family's fast recipe: :data:`FAST_RECIPE` with displacements in metres (``x_scale`` 1 instead of the
    #: paper's 5 m) and the clipping norm scaled alike (the loss is in x_scale units), measured for every member
    #: in ``benchmarks/recipe.py``
    extra_recipes = {"fast": {**FAST_RECIPE, "grad_clip": 5.0}}
    recipe_configs = {"fast": {"x_scale": 1.0}}
    default_recipe = "fast"

    def build(self) -> SaberNet:
        return SaberNet(self.config)

    def loss(self, module: SaberNet, x: WindowTensors) -> Tensor:
        terms = self.loss_terms(module, x)
        total = terms["prediction"] + terms["reconstruction"]
        if "kl_propagated" in terms:
            total = total + self.config.beta1 * terms["kl_propagated"] + self.config.beta2 * terms["kl_current"]
        return total

    def loss_terms(self, module: SaberNet, x: WindowTensors) -> dict[str, Tensor]:
        """Prediction and reconstruction errors [scaled units] and, if variational, both KL terms (unweighted)."""
        observed = x.vehicle_mask[:, :, None]  # (B, N, 1) over steps
        return {name: masked_mean(values, observed) for name, values in self.step_errors(module, x).items()}

    def step_errors(self, module: SaberNet, x: WindowTensors) -> dict[str, Tensor]:
        """Each loss term per vehicle and step, ``(B, N, T'-1)`` [scaled units], unmasked: the prediction error of
        steps 1.., the reconstruction error of steps ..T'-2 and, if variational, both KL terms."""
        cfg = self.config
        out = module(x, sample=module.training)
        X = x.X.transpose(1, 2) / cfg.x_scale
        errors = {
            "prediction": l2(out.x_pred, X[:, :, 1:], eps=1e-8),
            "reconstruction": l2(out.x_rec[:, :, :-1], X[:, :, :-1], eps=1e-8),
        }
        if out.sigma is not None:
            errors["kl_propagated"] = kl_standard_normal(out.mu_next, out.sigma_next)
            errors["kl_current"] = kl_standard_normal(out.mu[:, :, :-1], out.sigma[:, :, :-1])
        return errors

    def reconstruction_errors(self, frames: FrameTensors) -> tuple[float, float]:
        """Mean reconstruction error over ``frames``' windows and that of an all-zero output [m].

        A run whose error is no lower than the all-zero output's has an untrained reconstruction half.
        """
        scale = self.config.x_scale

        def terms(x: WindowTensors) -> dict[str, Tensor]:
            X = x.X.transpose(1, 2)[:, :, :-1] / scale
            zero = masked_mean(l2(torch.zeros_like(X), X), x.vehicle_mask[:, :, None])
            return {"model": self.loss_terms(self.module, x)["reconstruction"], "zero": zero}

        means = self._window_means(frames, terms)
        return scale * means["model"], scale * means["zero"]

    def check_fit(self, val: FrameTensors) -> None:
        """Warns when the validation split shows the reconstruction untrained."""
        model, zero = self.reconstruction_errors(val)
        if model >= zero:
            warnings.warn(
                f"{self.name} seed {self.train_config.seed}: the reconstruction did not train (validation error "
                f"{model:.2f} m, an all-zero output's {zero:.2f} m): the run predicts without the paper's "
                "reconstruction; after a full budget, train another seed",
                RuntimeWarning,
                stacklevel=4,
            )

    def errors(self, module: SaberNet, x: WindowTensors) -> Tensor:
        cfg = self.config
        out = module(x)
        target = x.X.transpose(1, 2)[:, :, 1:]  # (B, N, T-1, 2) [m]
        if cfg.score_samples:
            g = torch.Generator(device=out.mu_next.device).manual_seed(self.train_config.seed)
            eps = torch.randn((cfg.score_samples, *out.mu_next.shape), generator=g, device=g.device)
            pred = module.f_dec(out.mu_next + eps * out.sigma_next) * cfg.x_scale
            err = l2(pred, target).mean(0)
        else:
            err = l2(out.x_pred * cfg.x_scale, target)
        err = F.pad(err, (1, 0), value=math.nan)  # step 0 has no prediction
        return err.transpose(1, 2)

    def starts_errors(self, frames: FrameTensors, starts: np.ndarray) -> np.ndarray:
        """:meth:`Detector.starts_errors`, each step embedded once.

        A step's embedding and lane features depend on its own inputs and on which vehicles the window
        holds, so the windows of a run of consecutive starts that hold the same vehicles share them
        (:func:`~saber_sim.features.shared_window_runs`): equal to the window-by-window errors to float
        tolerance. Models scored by sampling are scored window by window.
        """
        cfg, T = self.config, self.window
        if cfg.score_samples:
            return super().starts_errors(frames, starts)
        errors = np.full((len(starts), T, frames.n_slots), np.nan)
        module: SaberNet = self.module
        with self.scoring():
            for run, span, x in self._runs(frames, starts):
                mu, sigma = module.latents(module.recur(_windows(module.embed(x), T)))
                p_lv = module.lane_features(x)
                mu_next, _ = module.propagate(
                    _head(mu), _head(sigma), _head(None if p_lv is None else _windows(p_lv, T))
                )
                target = _windows(x.X.transpose(1, 2), T)[:, :, 1:]  # (K, N, T-1, 2) [m]
                err = F.pad(l2(module.f_dec(mu_next) * cfg.x_scale, target), (1, 0), value=math.nan)
                err = err.transpose(1, 2).to("cpu", torch.float64).numpy()  # (K, T, N)
                errors[np.searchsorted(starts, run)] = np.where(span.vehicle_mask[:, None], err, np.nan)
        return errors

    def causal_vehicle_scores(self, frames: FrameTensors) -> np.ndarray:
        """The online per-vehicle score ``(F, N)`` (:meth:`Detector.causal_vehicle_scores`), each step embedded once.

        As in :meth:`starts_errors` the windows of a run share each step's embedding, and only the
        last step of each window is propagated and decoded (as :class:`SaberStepScorer` does): equal
        to the window-by-window score to float tolerance. Models scored by sampling or propagated by
        an LSTM are scored window by window.
        """
        cfg, T = self.config, self.window
        if cfg.score_samples or cfg.propagation == "lstm":
            return super().causal_vehicle_scores(frames)
        out = np.full((len(frames), frames.n_slots), np.nan)
        module: SaberNet = self.module
        with self.scoring():
            for run, span, x in self._runs(frames, window_starts(frames, T)):
                p_lv = module.lane_features(x, slice(T - 2, -1))  # (1, N, K, D): each window's step T-2
                pred = module.predict_last(
                    _windows(module.embed(x, slice(0, -1)), T - 1),
                    None if p_lv is None else p_lv[0].transpose(0, 1)[:, :, None],
                )
                err = l2(pred * cfg.x_scale, x.X[0, T - 1 :]).to("cpu", torch.float64).numpy()  # (K, N) [m]
                out[run + T - 1] = np.where(span.vehicle_mask, err, np.nan)
        return out

    def _runs(
        self, frames: FrameTensors, starts: np.ndarray
    ) -> Iterator[tuple[np.ndarray, WindowBatch, WindowTensors]]:
        """Per run of :func:`~saber_sim.features.shared_window_runs`: its starts, and the frames it spans as one
        window, as a batch and as tensors."""
        T = self.window
        for run in shared_window_runs(frames, starts, T, self.eval_batch_size):
            span = gather(frames, run[:1], len(run) + T - 1, self.radius)
            yield run, span, to_tensors(span, self.device)

    def window_latents(self, batch: WindowBatch) -> np.ndarray:
        """Propagated latent mean of each vehicle at each window's last step, ``(B, N, j)`` (the paper's Fig. 5a)."""
        self.module.eval()
        with torch.no_grad():
            out = self.module(to_tensors(batch, self.device))
        return out.mu_next[:, :, -1].to("cpu", torch.float64).numpy()

    def step_scorer(self) -> SaberStepScorer:
        """A new online scorer of one stream of windows (see :class:`SaberStepScorer`)."""
        return SaberStepScorer(self)


class SaberStepScorer:
    """Scores the last step of each window of a stream, one window per step, reusing embeddings.

    ``scorer(batch, vehicle_ids, t)`` takes a single window (``B = 1``) ending at step ``t``
    whose slots hold ``vehicle_ids`` and returns the last step's errors ``(N,)`` [m], equal to
    ``window_errors(batch)[0, -1]`` to float tolerance. The prediction of step t needs only
    the GRU over steps t-T'+1..t-1, ``p_LV`` of step t-1 (all steps for the LSTM propagation)
    and X_t. A step's embedding ``f_e(p_VV)`` depends on its own inputs and on which vehicles
    the window holds, so while consecutive windows hold the same vehicles in the same slots,
    only the newest step is embedded; any other window is embedded whole. Models scored by
    sampling (``score_samples > 0``) are scored by :meth:`~SaberDetector.window_errors`.
    """

    def __init__(self, detector: SaberDetector) -> None:
        self.detector = detector
        self._vehicles: tuple[int, ...] = ()
        self._t: int | None = None
        self._embedded: Tensor | None = None  # (1, N, T-1, E) of the last window

    def __call__(self, batch: WindowBatch, vehicle_ids: np.ndarray, t: int) -> np.ndarray:
        det = self.detector
        if batch.X.shape[0] != 1:
            raise ValueError(f"a step scorer takes one window at a time, got a batch of {batch.X.shape[0]}")
        if det.config.score_samples:
            return det.window_errors(batch)[0, -1]
        module: SaberNet = det.module
        if module.training:
            module.eval()
        T = batch.X.shape[1]
        vehicles = tuple(int(v) for v in vehicle_ids)
        with torch.inference_mode():
            x = to_tensors(batch, det.device)
            if vehicles == self._vehicles and self._t == t - 1 and self._embedded is not None:
                e = torch.cat([self._embedded[:, :, 1:], module.embed(x, slice(T - 2, T - 1))], dim=2)
            else:
                e = module.embed(x, slice(0, T - 1))
            self._vehicles, self._t, self._embedded = vehicles, t, e
            if det.config.propagation == "lstm":  # recurrent: propagates the whole sequence
                mu, sigma = module.latents(module.recur(e))
                mu_next, _ = module.propagate(mu, sigma, module.lane_features(x, slice(0, T - 1)))
                pred = module.f_dec(mu_next[:, :, -1])
            else:  # one step, and the mean's step does not involve sigma
                pred = module.predict_last(e, module.lane_features(x, slice(T - 2, T - 1)))
            pred = pred * det.config.x_scale  # (1, N, 2) [m]
            err = l2(pred, x.X[:, -1])[0].to("cpu", torch.float64).numpy()
        return np.where(batch.vehicle_mask[0], err, np.nan)


class SaberVAE(SaberDetector):
    name = "saber-vae"
    Config = SaberVAEConfig
    train_defaults = {"lr": 5e-5, "batch_size": 32}


class SaberAE(SaberDetector):
    name = "saber-ae"
    Config = SaberAEConfig
    train_defaults = {"lr": 5e-5, "batch_size": 64}


class AttLSTMVAE(SaberDetector):
    name = "att-lstm-vae"
    Config = AttLSTMVAEConfig
    train_defaults = {"lr": 5e-5, "batch_size": 32}


class VVRAE(SaberDetector):
    name = "vv-rae"
    Config = VVRAEConfig
    train_defaults = {"lr": 5e-4, "batch_size": 128}


class RAEPred(SaberDetector):
    name = "rae-pred"
    Config = RAEPredConfig
    train_defaults = {"lr": 5e-5, "batch_size": 32}
