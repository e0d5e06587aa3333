"""STGAE / STGAE-KDE: adjacency, loss, shapes, a training step, optimiser and schedule, KDE scoring, persistence."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch

from saber_sim.data.schema import COLUMNS, conform
from saber_sim.features import WINDOW, frame_tensors, gather, window_starts
from saber_sim.models import load_detector
from saber_sim.models.base import load_checkpoint
from saber_sim.models.stgae import (
    MAX_NLL,
    STGAE,
    STGAEKDE,
    STGAENet,
    bivariate_nll,
    position_errors,
    relative_adjacency,
    sample_bivariate,
)
from saber_sim.models.torch_base import TrainConfig, to_tensors

DT = 0.2  # [s]
SPEED = 25.0  # [m/s]


def _table(n_episodes: int = 3, steps: int = 30, jump_at: int | None = None, seed: int = 0) -> pd.DataFrame:
    """Two vehicles per episode driving straight at ~SPEED along x, in lanes y = 0 and 4 [m].

    ``jump_at``: vehicle 0 jumps 3 m sideways at that step (an abrupt lateral move).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(steps)
    rows = []
    for ep in range(n_episodes):
        for vid, (x0, y0) in enumerate([(0.0, 0.0), (20.0, 4.0)]):
            speed = SPEED + rng.normal(0.0, 0.5)
            x = x0 + speed * DT * t + rng.normal(0.0, 0.02, steps)
            y = y0 + rng.normal(0.0, 0.02, steps)
            if jump_at is not None and vid == 0:
                y[jump_at:] += 3.0
            vx = np.concatenate([[speed], np.diff(x) / DT])
            vy = np.concatenate([[0.0], np.diff(y) / DT])
            part = pd.DataFrame({"episode_id": ep, "t": t, "vehicle_id": vid, "x": x, "y": y, "vx": vx, "vy": vy})
            rows.append(part)
    df = pd.concat(rows, ignore_index=True)
    for col, dtype in COLUMNS.items():
        if col in df:
            continue
        df[col] = "" if dtype == "str" else np.zeros(len(df), dtype=dtype)
    df["time_s"] = df["t"] * DT
    df["speed"] = np.hypot(df["vx"], df["vy"])
    df["on_road"] = True
    df["behavior"] = "normal"
    df["front_x"], df["front_y"], df["front_ok"] = df["x"] + 5.0, df["y"], True
    return conform(df)


def _frames(**kw):
    return frame_tensors(_table(**kw), dt=DT)


TINY = {"epochs": 3, "batch_size": 16, "progress": False}


@pytest.fixture(scope="module")
def train_frames():
    return _frames(n_episodes=3, steps=30)


@pytest.fixture(scope="module")
def stgae(train_frames):
    return STGAE(train=TINY).fit(train_frames)


@pytest.fixture(scope="module")
def stgae_kde(train_frames):
    return STGAEKDE(train=TINY).fit(train_frames)


# -- adjacency ------------------------------------------------------------------------------
def test_adjacency_symmetric_normalised_and_absent_disconnected():
    torch.manual_seed(0)
    X = torch.randn(2, 4, 3, 2)
    present = torch.tensor([[True, True, False], [True, True, True]])
    A = relative_adjacency(X, present)
    assert A.shape == (2, 4, 3, 3)
    torch.testing.assert_close(A, A.transpose(-1, -2))
    # absent slot 2 of window 0: only its self-loop, normalised to 1
    assert torch.all(A[0, :, 2, :2] == 0) and torch.all(A[0, :, :2, 2] == 0)
    torch.testing.assert_close(A[0, :, 2, 2], torch.ones(4))
    # D^-1/2 (W + I) D^-1/2 against a hand computation for window 1, step 0
    x = X[1, 0]
    W = 1.0 / torch.cdist(x, x).fill_diagonal_(1.0)
    W = W.fill_diagonal_(0.0) + torch.eye(3)
    d = W.sum(1).rsqrt()
    torch.testing.assert_close(A[1, 0], d[:, None] * W * d[None, :])
    torch.testing.assert_close(relative_adjacency(X, present, laplacian=True), torch.eye(3) - A)


@pytest.mark.parametrize("case", ["lone", "identical"])
def test_adjacency_finite_for_lone_agent_and_identical_displacements(case):
    X = torch.ones(1, 5, 3, 2) * 5.0
    present = torch.tensor([[True, False, False]]) if case == "lone" else torch.ones(1, 3, dtype=torch.bool)
    A = relative_adjacency(X, present)
    assert torch.isfinite(A).all()
    # identical displacements: MAAD's rule gives no edge, so each agent keeps only itself
    torch.testing.assert_close(A, torch.eye(3).expand(1, 5, 3, 3))


# -- loss and sampling ----------------------------------------------------------------------
def test_nll_matches_hand_computed_bivariate_gaussian():
    mu, s, rho = np.array([0.3, -0.2]), np.array([0.5, 2.0]), 0.6
    x = np.array([1.0, 0.7])
    cov = np.array([[s[0] ** 2, rho * s[0] * s[1]], [rho * s[0] * s[1], s[1] ** 2]])
    r = x - mu
    expected = 0.5 * r @ np.linalg.solve(cov, r) + np.log(2 * np.pi) + 0.5 * np.log(np.linalg.det(cov))
    params = torch.tensor([mu[0], mu[1], np.log(s[0]), np.log(s[1]), np.arctanh(rho)], dtype=torch.float64)
    got = bivariate_nll(params, torch.tensor(x))
    assert got.item() == pytest.approx(expected, rel=1e-10)


def test_samples_follow_the_predicted_gaussian():
    params = torch.tensor([1.0, -2.0, np.log(0.5), np.log(2.0), np.arctanh(-0.7)], dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    x = sample_bivariate(params, 20000, g).numpy()
    assert x.shape == (20000, 2)
    np.testing.assert_allclose(x.mean(0), [1.0, -2.0], atol=0.05)
    cov = np.cov(x.T)
    np.testing.assert_allclose(cov, [[0.25, -0.7], [-0.7, 4.0]], atol=0.1)


def test_position_error_is_cumulative_displacement_error():
    X = torch.zeros(1, 4, 1, 2)
    pred = X.clone()
    pred[0, 1, 0, 0] = 1.0  # one step 1 m too far along x: every later position is off by 1 m
    np.testing.assert_allclose(position_errors(pred, X)[0, :, 0].numpy(), [0.0, 1.0, 1.0, 1.0])


# -- network --------------------------------------------------------------------------------
def test_network_output_shapes_and_absent_latent_zero():
    frames = _frames(n_episodes=1)
    batch = gather(frames, window_starts(frames)[:6])
    X = torch.from_numpy(batch.X)
    present = torch.from_numpy(batch.vehicle_mask)
    present[0, 1] = False
    params, latent = STGAENet(WINDOW)(X, present)
    assert params.shape == latent.shape == (6, WINDOW, 2, 5)
    assert torch.isfinite(params).all()
    assert torch.all(latent[0, :, 1] == 0)


def test_one_sgd_step_lowers_the_loss_on_a_fixed_batch(train_frames):
    det = STGAE(train={"progress": False})
    x = to_tensors(gather(train_frames, window_starts(train_frames)[:32]))
    det.module.train()
    opt = torch.optim.SGD(det.module.parameters(), lr=det.train_config.lr)
    before = det.loss(det.module, x)
    opt.zero_grad()
    before.backward()
    opt.step()
    after = det.loss(det.module, x)
    assert torch.isfinite(before) and after.item() < before.item() - 1e-3


def test_loss_ignores_absent_agents(train_frames):
    det = STGAE(train={"progress": False})
    batch = gather(train_frames, window_starts(train_frames)[:4])
    x = to_tensors(batch)
    det.module.eval()
    with torch.no_grad():
        base = det.loss(det.module, x)
        x.vehicle_mask[:, 1] = False
        x.X[:, :, 1] = 0.0
        lone = det.loss(det.module, x)
        x.X[:, :, 1] = 1e3  # garbage in an absent slot must not matter
        assert det.loss(det.module, x).item() == pytest.approx(lone.item(), rel=1e-6)
    assert lone.item() != pytest.approx(base.item())


# -- optimiser, schedule, validation ---------------------------------------------------------
def test_stgae_trains_with_maads_sgd_and_steplr_others_keep_adam():
    cfg = STGAE.default_train_config()
    assert (cfg.optimizer, cfg.momentum, cfg.lr, cfg.lr_step, cfg.lr_gamma) == ("sgd", 0.0, 0.01, 150, 0.2)
    assert (cfg.epochs, cfg.batch_size, cfg.weight_decay, cfg.patience) == (250, 128, 0.0, None)
    params = list(STGAENet(WINDOW).parameters())
    assert type(cfg.make_optimizer(params)) is torch.optim.SGD
    assert TrainConfig(optimizer="sgd", momentum=0.9).make_optimizer(params).defaults["momentum"] == 0.9
    base = TrainConfig()
    assert (
        type(base.make_optimizer(params)) is torch.optim.Adam
        and base.make_scheduler(base.make_optimizer(params)) is None
    )


@pytest.mark.parametrize(
    "bad",
    [
        {"optimizer": "rmsprop"},
        {"momentum": 0.9},
        {"optimizer": "sgd", "momentum": -0.1},
        {"lr_step": 0},
        {"lr_gamma": 0.0},
    ],
)
def test_invalid_optimiser_settings_rejected(bad):
    with pytest.raises(ValueError):
        TrainConfig(**bad)


def _next_lrs(det, frames, **fit) -> list[float]:
    """Fit, recording after every epoch the learning rate the next epoch will use."""
    lrs = []
    det.fit(
        frames, on_epoch_end=lambda *_: lrs.append(det.training_state()["optimizer"]["param_groups"][0]["lr"]), **fit
    )
    return lrs


def test_lr_decays_by_gamma_every_lr_step_epochs(train_frames):
    det = STGAE(train={**TINY, "epochs": 5, "lr_step": 2, "lr_gamma": 0.2})
    lr = det.train_config.lr
    # stepped per epoch (3 optimiser steps each here), not per batch
    np.testing.assert_allclose(_next_lrs(det, train_frames), [lr, lr * 0.2, lr * 0.2, lr * 0.04, lr * 0.04], rtol=1e-12)


def test_resume_restores_the_schedule_and_matches_uninterrupted_training(train_frames, tmp_path, interrupted_fit):
    # lr_step 2, crash after epoch 0: a fresh scheduler would decay one epoch late
    train = {**TINY, "lr_step": 2, "lr_gamma": 0.2}
    val = _frames(n_episodes=2, seed=1)
    whole = STGAE(train=train)
    whole_lrs = _next_lrs(whole, train_frames, val=val)

    path = tmp_path / "run.pt"
    interrupted_fit(STGAE(train=train), train_frames, val, path, after_epoch=0)
    resumed = load_detector(path)
    lrs = _next_lrs(resumed, train_frames, val=val, resume=load_checkpoint(path)["training"])
    assert lrs == whole_lrs[1:] and resumed.history == whole.history
    for k, v in whole.module.state_dict().items():
        torch.testing.assert_close(resumed.module.state_dict()[k], v, rtol=0, atol=0)


def test_validation_loss_of_the_kept_weights_is_the_best_recorded(train_frames):
    """BatchNorm statistics are recalibrated every epoch, so the kept network is the one validated."""
    val = _frames(n_episodes=2, seed=1)
    det = STGAE(train={**TINY, "epochs": 4}).fit(train_frames, val)
    best = min(v for _, v in det.history)
    assert det.validation_loss(val) == pytest.approx(best, rel=1e-6, abs=1e-6)


def test_a_diverging_run_stops_and_keeps_its_best_weights(train_frames):
    val = _frames(n_episodes=2, seed=1)
    det = STGAE(train={**TINY, "epochs": 6, "patience": None})
    finite_loss = det.loss

    def diverging_loss(module, x):  # the optimiser blows up in the third epoch
        loss = finite_loss(module, x)
        return loss * math.nan if module.training and len(det.history) == 2 else loss

    det.loss = diverging_loss
    with pytest.warns(RuntimeWarning, match="non-finite training loss in epoch 3"):
        det.fit(train_frames, val)
    assert len(det.history) == 3 and math.isnan(det.history[-1][0]) and det.history[-1][1] is None
    assert det.validation_loss(val) == pytest.approx(min(v for _, v in det.history[:2]), rel=1e-6, abs=1e-6)
    assert np.isfinite(det.threshold_)


def test_loss_caps_each_entry_like_maads_density_clamp(train_frames):
    """An entry beyond MAAD's 1e-20 density floor adds MAX_NLL and no gradient (SGD stays finite)."""
    det = STGAE(train={"progress": False})
    x = to_tensors(gather(train_frames, window_starts(train_frames)[:8]))
    det.module.train()
    x.X[:, 5:] += 100.0  # displacements far outside any predicted Gaussian from step 5 on
    loss = det.loss(det.module, x)
    loss.backward()
    assert loss.item() <= MAX_NLL and all(torch.isfinite(p.grad).all() for p in det.module.parameters())
    det.module.zero_grad()
    x.X[:] += 100.0
    loss = det.loss(det.module, x)
    loss.backward()
    assert loss.item() == pytest.approx(MAX_NLL)
    assert all(not p.grad.any() for p in det.module.parameters() if p.grad is not None)


# -- detectors ------------------------------------------------------------------------------
def test_batchnorm_recalibrated_after_fit(stgae, train_frames):
    """Eval-mode statistics equal the train set's (one eval batch here), so both modes agree."""
    x = to_tensors(gather(train_frames, window_starts(train_frames)))
    with torch.no_grad():
        eval_loss = stgae.loss(stgae.module.eval(), x).item()
        train_loss = stgae.loss(stgae.module.train(), x).item()
    stgae.module.eval()
    assert eval_loss == pytest.approx(train_loss, rel=1e-3, abs=1e-3)


def test_detector_output_shapes_and_absent_nan(stgae, stgae_kde, train_frames):
    batch = gather(train_frames, window_starts(train_frames)[:5])
    batch.vehicle_mask[0, 1] = False
    for det in (stgae, stgae_kde):
        e = det.window_errors(batch)
        assert e.shape == (5, WINDOW, 2)
        assert np.isnan(e[0, :, 1]).all() and np.isfinite(np.delete(e.reshape(5, -1), 0, axis=0)).all()
        assert det.score_vehicles(train_frames).shape == (len(train_frames), 2)
        assert det.decision_function(train_frames).shape == (len(train_frames),)
    assert stgae_kde.n_train_codes == len(window_starts(train_frames)) * WINDOW * 2


def test_stgae_offline_score_is_max_over_samples_of_window_mean(stgae):
    frames = _frames(n_episodes=1, steps=WINDOW + 3, seed=2)
    starts = window_starts(frames)
    with torch.no_grad():
        e = stgae.sample_errors(stgae.module.eval(), to_tensors(gather(frames, starts)), stgae._generator()).numpy()
    K = e.shape[0]
    expected = np.zeros((len(frames), 2))
    for f in range(len(frames)):
        hits = [(w, f - s) for w, s in enumerate(starts) if 0 <= f - s < WINDOW]
        per_sample = np.mean([e[:, w, t] for w, t in hits], axis=0)  # (K, N)
        expected[f] = per_sample.max(axis=0)
    assert K == 20
    np.testing.assert_allclose(stgae.score_vehicles(frames), expected, rtol=1e-5)


def test_kde_scores_an_abrupt_lateral_jump_higher_and_locally(stgae_kde):
    normal = stgae_kde.score_vehicles(_frames(n_episodes=1, seed=1))
    jump = stgae_kde.score_vehicles(_frames(n_episodes=1, seed=1, jump_at=15))
    assert jump[15, 0] > np.nanmax(normal)
    # the same episode but for one displacement: the code at step t sees steps t-1..t+1 only
    far = np.r_[0:14, 17 : len(normal)]
    np.testing.assert_allclose(jump[far], normal[far], rtol=1e-6)


def test_kde_of_distinct_codes_equals_the_exact_density_of_every_code(stgae_kde):
    from scipy.special import logsumexp

    codes = stgae_kde.train_codes_.double().numpy()
    assert len(np.unique(codes, axis=0)) < len(codes) / 3  # overlapping windows repeat codes
    queries = stgae_kde.latent_codes(_frames(n_episodes=1, seed=4, jump_at=10)).astype(np.float64)
    h, dim = stgae_kde.config.bandwidth, codes.shape[1]
    d2 = ((queries[:, None, :] - codes[None]) ** 2).sum(-1)
    log_density = logsumexp(-d2 / (2 * h * h), axis=1) - np.log(len(codes)) - dim / 2 * np.log(2 * np.pi * h * h)
    np.testing.assert_allclose(stgae_kde.score_codes(queries), -log_density, rtol=1e-9)


@pytest.mark.parametrize("which", ["stgae", "stgae_kde"])
def test_save_load_gives_identical_scores(which, request, tmp_path):
    det = request.getfixturevalue(which)
    frames = _frames(n_episodes=1, seed=3, jump_at=12)
    det.save(tmp_path / "model.pt")
    loaded = load_detector(tmp_path / "model.pt")
    assert type(loaded) is type(det) and loaded.threshold_ == det.threshold_
    np.testing.assert_array_equal(loaded.score_vehicles(frames), det.score_vehicles(frames))
    np.testing.assert_array_equal(loaded.causal_vehicle_scores(frames), det.causal_vehicle_scores(frames))
