"""MAAD's own STGAE-KDE, STGAE and CVM against saber-sim's ``stgae-kde`` and ``cvm`` on one MAAD export.

    saber-sim generate --preset maad --seed 0 --out data/maad --maad-export
    python benchmarks/maad_reference.py --maad-repo PATH [--data data/maad] [--epochs 250] [--seed 0]
                                        [--out out/maad_reference] [--kde exact|sklearn]

PATH is a checkout of MAAD's code (github.com/againerju/maad_highway); it is read, never
changed. Its code runs from a scratch copy in ``OUT/maad_code``, patched as follows (each patch
must apply, else the script stops and names it):

- ``.cuda()`` removed from ``train_stgae.py`` and ``test_stgae.py`` (CPU), and the checkpoint
  loaded with ``map_location="cpu"``;
- ``nx.from_numpy_matrix`` -> ``nx.from_numpy_array`` in ``src/utils.py`` (removed in networkx 3.0);
- ``int(seg["seq_id"][0])`` -> ``int(seg["seq_id"][0, 0])`` in ``src/evaluation.py`` (numpy 2 refuses
  ``int()`` of a one-element 1-d array);
- ``config_stgae_train.yaml``: ``num_epochs`` set to ``--epochs`` (published: 250), nothing else.

``datasets/maad`` in the copy links to ``OUT/maad_input``: the export (``DATA/maad``) with every
scene kept to one agent set, as MAAD's recordings are and its evaluation needs (it stacks every
agent's predictions of a frame): a scene whose agent leaves the road's recorded stretch early ends
before the first frame that agent is missing from (the scenes cut and the frames dropped are
printed and recorded). MAAD's scripts run with
``torch.manual_seed(--seed)``, one torch thread and torch's ``file_system`` sharing strategy (with the
default one, MAAD's data loaders run out of file descriptors on ``maad-v3``'s test split); they need
torch, numpy, networkx, pyyaml, matplotlib, scikit-learn, pandas, joblib and tqdm in the interpreter
``--python`` (default: this one).

Steps (finished ones are reused from OUT):

1. Equivalence check on a few test windows: saber-sim's ``STGAENet`` given MAAD's weights and
   MAAD's own input tensors against MAAD's ``stgae`` (parameters and codes, train and eval mode,
   running statistics), saber-sim's relative Laplacian against MAAD's ``seq_to_graph``, and
   saber-sim's windows against MAAD's (displacements). Prints the largest differences.
2. MAAD's pipeline: ``train_stgae.py``, ``test_stgae.py`` on ``train`` (the KDE's codes) and on
   ``test`` (STGAE's own scores and the test codes), the KDE (``--kde exact``: an exact Gaussian
   KDE with MAAD's bandwidth over MAAD's exported codes, scored and evaluated with MAAD's
   ``src.utils`` / ``src.evaluation``; ``--kde sklearn``: MAAD's ``train_one_class.py`` and
   ``test_one_class.py``, scikit-learn's tree KDE, slow and inexact far from the data), and
   ``test_linear_model.py`` (CVM). If MAAD's SGD turns non-finite, the last epoch whose loss and
   weights are finite is tested (saber-sim stops there too) and the output says so.
3. saber-sim: ``stgae-kde`` (same epochs and seed) and ``cvm`` on the dataset's train split, in
   ``OUT/runs/<model>-seed<k>`` (a finished run there, e.g. one of ``evaluate --models`` with the
   same epochs and seed, is reused).
4. All runs through saber-sim's metrics (MAAD's frame scores joined to the dataset's frame
   labels, checked against MAAD's), printed side by side as Table 1 and Table 3, with MAAD's own
   metric values beside; written to ``OUT/maad_reference.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from saber_sim.cli import run_reporting_errors
from saber_sim.data.io import read_dataset, read_meta
from saber_sim.features import frame_tensors, gather
from saber_sim.models.kde import GaussianKDE
from saber_sim.models.stgae import STGAEKDE, STGAEKDEConfig, STGAENet, bivariate_nll, relative_adjacency
from saber_sim.models.windows import to_tensors
from saber_sim.offline.evaluation import evaluate
from saber_sim.offline.metrics import frame_table, to_markdown
from saber_sim.offline.training import train_run
from saber_sim.runs import CHECKPOINT
from saber_sim.util.jsonable import plain

CODE_FILES = ("models", "src", "config", "train_stgae.py", "test_stgae.py", "train_one_class.py")
CODE_FILES += ("test_one_class.py", "test_linear_model.py")
#: file -> (old, new) replacements applied to the scratch copy; every one must match
PATCHES = {
    "src/utils.py": [("nx.from_numpy_matrix(", "nx.from_numpy_array(")],
    "src/evaluation.py": [('int(seg["seq_id"][0])', 'int(seg["seq_id"][0, 0])')],
    "train_stgae.py": [(".cuda()", "")],
    "test_stgae.py": [
        (".cuda()", ""),
        ("torch.load(checkpoint_path)", "torch.load(checkpoint_path, map_location='cpu')"),
    ],
}
#: MAAD's stgae parameter names -> saber-sim's STGAENet ones (tpcnns.4 and prelus.4 are unused by MAAD's forward)
KEY_MAP = {
    "st_gcns.0.gcn.conv": "stgcn.graph",
    "st_gcns.0.tcn.0": "stgcn.graph_norm",
    "st_gcns.0.tcn.1": "stgcn.graph_act",
    "st_gcns.0.tcn.2": "stgcn.temporal",
    "st_gcns.0.tcn.3": "stgcn.temporal_norm",
    "st_gcns.0.residual.0": "stgcn.residual",
    "st_gcns.0.residual.1": "stgcn.residual_norm",
    "st_gcns.0.prelu": "stgcn.out",
    "tpcnn_ouput": "convs.4",
    **{f"tpcnns.{k}": f"convs.{k}" for k in range(4)},
    **{f"prelus.{k}": f"prelus.{k}" for k in range(4)},
}
BANDWIDTH = STGAEKDEConfig().bandwidth


# -- the scratch copy ---------------------------------------------------------------------
def scratch_copy(repo: Path, code: Path, export: Path, epochs: int) -> None:
    """Copy MAAD's code from ``repo`` into ``code`` (keeping ``code/experiments``), patch it, link the data."""
    missing = [f for f in CODE_FILES if not (repo / f).exists()]
    if missing:
        raise SystemExit(f"--maad-repo {repo}: no {missing}; expected a checkout of againerju/maad_highway")
    code.mkdir(parents=True, exist_ok=True)
    for name in CODE_FILES:
        dst = code / name
        if dst.is_dir():
            shutil.rmtree(dst)
        (shutil.copytree if (repo / name).is_dir() else shutil.copy2)(repo / name, dst)
    for name, patches in PATCHES.items():
        text = (code / name).read_text()
        for old, new in patches:
            if old not in text:
                raise SystemExit(f"MAAD's {name} has no {old!r}: the checkout differs from the one this script patches")
            text = text.replace(old, new)
        (code / name).write_text(text)
    config = code / "config" / "config_stgae_train.yaml"
    text, n = re.subn(r"num_epochs:\s*\d+", f"num_epochs: {epochs}", config.read_text())
    if n != 1:
        raise SystemExit(f"{config}: expected one num_epochs entry")
    config.write_text(text)
    (code / "experiments").mkdir(exist_ok=True)
    link = code / "datasets" / "maad"
    link.parent.mkdir(exist_ok=True)
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(export.resolve(), target_is_directory=True)


def constant_agents(export: Path, folder: Path) -> dict[str, int]:
    """``export`` copied to ``folder`` with each scene kept to one agent set: a scene is cut before the first frame
    one of its agents is missing from. Returns ``{"split/file": frames dropped}`` of the scenes cut."""
    if folder.exists():  # an earlier run's copy; anything else there is not this script's to delete
        foreign = [p for p in folder.rglob("*") if p.is_file() and (p.suffix != ".txt" or p.parent.parent != folder)]
        if foreign:
            raise SystemExit(f"{foreign[0]} was not written by this script; choose another --out")
        shutil.rmtree(folder)
    cut = {}
    for src in sorted(export.glob("*/*.txt")):
        dst = folder / src.parent.name / src.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        lines = src.read_text().splitlines(keepends=True)
        rows = np.loadtxt(lines, ndmin=2) if lines else np.zeros((0, 7))
        frames, counts = np.unique(rows[:, 0], return_counts=True)
        short = np.flatnonzero(counts < len(np.unique(rows[:, 2])))
        if not len(short):
            shutil.copy2(src, dst)
            continue
        end = frames[short[0]]
        dst.write_text("".join(line for line, frame in zip(lines, rows[:, 0]) if frame < end))
        cut[f"{src.parent.name}/{src.name}"] = int(len(frames) - short[0])
    return cut


def run_maad(code: Path, python: str, script: str, config: str, seed: int) -> None:
    """Run one of MAAD's scripts in ``code`` as ``__main__``, seeded, one torch thread, no display."""
    boot = (
        f"import runpy, sys, torch; torch.manual_seed({seed}); torch.set_num_threads(1); "
        # MAAD's loaders pass every window to the main process through a file descriptor of its own, by default
        "torch.multiprocessing.set_sharing_strategy('file_system'); "
        f"sys.argv = [{script!r}, '--config', {config!r}]; runpy.run_path({script!r}, run_name='__main__')"
    )
    env = {**os.environ, "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": str(code)}
    log = code / "logs" / f"{Path(script).stem}_{config.removesuffix('.yaml')}.log"
    log.parent.mkdir(exist_ok=True)
    with open(log, "w") as out:
        done = subprocess.run([python, "-c", boot], cwd=code, env=env, stdout=out, stderr=subprocess.STDOUT)
    if done.returncode:
        raise SystemExit(f"MAAD's {script} --config {config} failed (exit {done.returncode}); see {log}")


def new_dir(parent: Path, before: set[str]) -> Path:
    """The one folder of ``parent`` not in ``before``."""
    new = sorted(set(os.listdir(parent)) - before)
    if len(new) != 1:
        raise SystemExit(f"expected one new folder in {parent}, found {new}")
    return parent / new[0]


def write_yaml(path: Path, entries: dict) -> None:
    """A flat YAML config (JSON scalars are YAML)."""
    path.write_text("".join(f"{k}: {json.dumps(v)}\n" for k, v in entries.items()))


# -- MAAD's pipeline ------------------------------------------------------------------------
def maad_pipeline(code: Path, python: str, epochs: int, seed: int, kde: str, state: dict) -> dict:
    """Train and test MAAD's STGAE, its KDE and CVM (steps in ``state`` are reused); returns ``state``."""
    exp = code / "experiments"
    if "train_run" not in state:
        before = set(os.listdir(exp))
        run_maad(code, python, "train_stgae.py", "config_stgae_train.yaml", seed)
        state["train_run"] = new_dir(exp, before).name
        _save_state(code, state)
    run = exp / state["train_run"]
    if "checkpoint" not in state:
        state.update(choose_checkpoint(run, epochs))
        _save_state(code, state)
    for split in ("train", "test"):
        key = f"features_{split}"
        if key not in state:
            cfg = f"config_ref_stgae_{split}.yaml"
            write_yaml(
                code / "config" / cfg, {"run_name": run.name, "checkpoint": state["checkpoint"], "test_set": split}
            )
            before = set(os.listdir(run))
            run_maad(code, python, "test_stgae.py", cfg, seed)
            state[key] = new_dir(run, before).name
            _save_state(code, state)
    if f"kde_{kde}" not in state:
        state[f"kde_{kde}"] = (
            kde_exact(code, run, state) if kde == "exact" else kde_sklearn(code, python, run, state, seed)
        )
        _save_state(code, state)
    if "cvm" not in state:
        before = set(os.listdir(exp))
        run_maad(code, python, "test_linear_model.py", "config_linear_test.yaml", seed)
        cvm_run = new_dir(exp, before)
        state["cvm"] = str((cvm_run / os.listdir(cvm_run)[0]).relative_to(code))
        _save_state(code, state)
    return state


def choose_checkpoint(run: Path, epochs: int) -> dict:
    """The last epoch whose training loss and saved weights are finite (normally ``epochs``)."""
    with open(run / "00_metrics.pkl", "rb") as f:
        losses = pickle.load(f)["loss"]
    for epoch in range(epochs, 0, -1):
        weights = torch.load(run / f"epoch_{epoch:03}.pth", map_location="cpu", weights_only=True)
        if np.isfinite(losses[epoch - 1]) and all(torch.isfinite(w).all() for w in weights.values()):
            first_bad = next((e + 1 for e, v in enumerate(losses) if not np.isfinite(v)), None)
            return {"checkpoint": f"epoch_{epoch:03}.pth", "epoch": epoch, "first_nonfinite_epoch": first_bad}
    raise SystemExit(f"{run}: no epoch with a finite loss and finite weights")


def kde_exact(code: Path, run: Path, state: dict) -> str:
    """An exact KDE over MAAD's exported codes, scored and evaluated with MAAD's own functions."""
    utils, evaluation = import_maad(code, "src.utils", "src.evaluation")
    train = utils.load_prediction_data(run / state["features_train"] / "prediction_data.pkl")
    test = utils.load_prediction_data(run / state["features_test"] / "prediction_data.pkl")
    X, _ = utils.get_latent_features(train)
    Y, shapes = utils.get_latent_features(test)
    scores = -GaussianKDE(BANDWIDTH).fit(X).score_samples(Y)
    eval_dict = evaluation.get_eval_dict_from(
        utils.add_scores_to_data_dict(test, shapes, scores), model_type="one-class"
    )
    out = run / "eval_exact_kde"
    out.mkdir(exist_ok=True)
    with open(out / "eval_data.pkl", "wb") as f:
        pickle.dump(eval_dict, f)
    (out / "results.json").write_text(json.dumps(maad_metrics(evaluation, eval_dict)))
    return str(out.relative_to(code))


def kde_sklearn(code: Path, python: str, run: Path, state: dict, seed: int) -> str:
    """MAAD's own ``train_one_class.py`` / ``test_one_class.py`` (scikit-learn's tree KDE)."""
    exp = code / "experiments"
    write_yaml(
        code / "config" / "config_ref_kde_train.yaml",
        {
            "method": "kde",
            "feature_encoder_directory": run.name,
            "latent_feature_directory": state["features_train"],
            "kde_bandwidth": BANDWIDTH,
        },
    )
    before = set(os.listdir(exp))
    run_maad(code, python, "train_one_class.py", "config_ref_kde_train.yaml", seed)
    kde_run = new_dir(exp, before)
    write_yaml(
        code / "config" / "config_ref_kde_test.yaml",
        {
            "run_name": kde_run.name,
            "feature_encoder_directory": run.name,
            "latent_feature_directory": state["features_test"],
        },
    )
    before = set(os.listdir(kde_run))
    run_maad(code, python, "test_one_class.py", "config_ref_kde_test.yaml", seed)
    return str(new_dir(kde_run, before).relative_to(code))


def maad_metrics(evaluation, eval_dict: dict) -> dict:
    """MAAD's four metrics of an ``eval_dict``, with MAAD's functions (as its test scripts)."""
    y, s = evaluation.filter_ignore_regions(*evaluation.get_y_true_y_pred(eval_dict))
    fpr, tpr, _ = evaluation.ad_roc(y, s)
    return {
        "auroc": evaluation.ad_auroc(y, s),
        "aupr-abnormal": evaluation.ad_aupr(y, s),
        "aupr-normal": evaluation.ad_aupr(1 - y, -s),
        "fpr @ 95-tpr": evaluation.fpr_at_95tpr(tpr, fpr),
    }


def import_maad(code: Path, *modules: str) -> list:
    """MAAD's modules imported from the scratch copy (it goes first on ``sys.path``)."""
    import importlib

    if str(code) not in sys.path:
        sys.path.insert(0, str(code))
    return [importlib.import_module(m) for m in modules]


def _save_state(code: Path, state: dict) -> None:
    (code / "reference_state.json").write_text(json.dumps(state, indent=2))


def frame_scores_of(eval_dir: Path, test_dir: Path, labels: pd.DataFrame, model: str, seed: int) -> pd.DataFrame:
    """MAAD's frame scores as a saber-sim score table; MAAD's frame labels must equal the dataset's."""
    with open(eval_dir / "eval_data.pkl", "rb") as f:
        eval_dict = pickle.load(f)
    files = os.listdir(test_dir)  # MAAD's seq_id is the index in this listing (src/dataset.py)
    rows = [
        (
            int(re.search(r"(\d+)\.txt$", files[int(seq)]).group(1)),
            int(fid),
            float(fr["pred"]),
            int(fr["gt"]["major_label"]),
        )
        for seq, frames in eval_dict.items()
        for fid, fr in frames.items()
    ]
    df = pd.DataFrame(rows, columns=["episode_id", "t", "score", "maad_label"])
    joined = df.merge(labels[["episode_id", "t", "label"]], on=["episode_id", "t"], how="left")
    bad = joined["label"].isna() | (joined["label"] != joined["maad_label"])
    if bad.any():
        raise SystemExit(f"{int(bad.sum())} of MAAD's frames disagree with the dataset's frame labels; wrong export?")
    return df.drop(columns="maad_label").assign(model=model, seed=seed)


# -- the equivalence check -------------------------------------------------------------------
def equivalence_check(code: Path, data: Path, seed: int, n_files: int = 4) -> dict[str, float]:
    """Largest differences between MAAD's and saber-sim's adjacency, windows, network and loss."""
    dataset, stgae, loss = import_maad(code, "src.dataset", "models.stgae", "src.loss")
    sample = code / "check_data"
    if sample.exists():
        shutil.rmtree(sample)
    sample.mkdir()
    test_dir = data / "maad" / "test"
    names = sorted(n for n in os.listdir(test_dir) if n.startswith("abnormal"))[:n_files]
    for n in names:
        (sample / n).symlink_to((test_dir / n).resolve())
    maad_data = dataset.MAADDataset(str(sample), obs_len=15, adj_type="relative")
    torch.manual_seed(seed)
    theirs = stgae.stgae(n_stgcnn=1, n_cnn=5, output_feat=5, seq_len=15, kernel_size=3, output_encoder_features=True)
    ours = STGAENet(15)
    ours.load_state_dict({_our_key(k): v for k, v in theirs.state_dict().items() if _our_key(k) is not None})
    frames = frame_tensors(read_dataset(data, ("test",))["test"], float(read_meta(data)["dt"]))
    files = os.listdir(sample)
    diffs = {"adjacency": 0.0, "window displacements": 0.0, "loss": 0.0}
    X_all, A_all, out_train = [], [], []
    theirs.train()
    for i in range(len(maad_data)):
        obs, rel, fid, seq, _, V, A = (t[None] for t in maad_data[i])
        X, A = V.float(), A.float()  # (1, T, N, 2), (1, T, N, N)
        present = torch.ones(1, X.shape[2], dtype=torch.bool)
        diffs["adjacency"] = max(diffs["adjacency"], (relative_adjacency(X, present) - A).abs().max().item())
        episode = int(re.search(r"(\d+)\.txt$", files[int(seq[0, 0])]).group(1))
        start = np.flatnonzero((frames.episode_id == episode) & (frames.t == int(fid[0, 0, 0, 0])))
        x = to_tensors(gather(frames, start))
        mine = STGAEKDE().displacements(x)[:, :, x.vehicle_mask[0]]
        diffs["window displacements"] = max(diffs["window displacements"], (mine - X).abs().max().item())
        v, _, feat = theirs(X.permute(0, 3, 1, 2), A[0])
        params = v.permute(0, 2, 3, 1)
        theirs_loss = loss.bivariate_loss(params[0], X[0]).item()
        ours_loss = bivariate_nll(params[0], X[0]).clamp(max=-np.log(1e-20)).mean().item()
        diffs["loss"] = max(diffs["loss"], abs(theirs_loss - ours_loss))
        X_all.append(X[0])
        A_all.append(A[0])
        out_train.append((params[0].detach(), feat[0].permute(0, 2, 1).detach()))
    n_max = max(x.shape[1] for x in X_all)
    X_pad = torch.stack([torch.nn.functional.pad(x, (0, 0, 0, n_max - x.shape[1])) for x in X_all])
    present = torch.stack([torch.arange(n_max) < x.shape[1] for x in X_all])
    ours.train()
    params, codes = ours(X_pad, present)
    diffs["params (train mode)"] = max(
        (params[i, :, p] - t[0]).abs().max().item() for i, (t, p) in _pairs(out_train, present)
    )
    diffs["codes (train mode)"] = max(
        (codes[i, :, p] - t[1]).abs().max().item() for i, (t, p) in _pairs(out_train, present)
    )
    ours_buffers = dict(ours.named_buffers())
    diffs["running statistics"] = max(
        (ours_buffers[_our_key(k)].float() - b.float()).abs().max().item()
        for k, b in theirs.named_buffers()
        if "running" in k
    )
    theirs.eval(), ours.eval()
    with torch.no_grad():
        params, codes = ours(X_pad, present)
        worst_p = worst_c = 0.0
        for i in range(len(X_all)):
            v, _, feat = theirs(X_all[i][None].permute(0, 3, 1, 2), A_all[i])
            n = X_all[i].shape[1]
            worst_p = max(worst_p, (params[i, :, :n] - v.permute(0, 2, 3, 1)[0]).abs().max().item())
            worst_c = max(worst_c, (codes[i, :, :n] - feat[0].permute(0, 2, 1)).abs().max().item())
    diffs["params (eval mode)"], diffs["codes (eval mode)"] = worst_p, worst_c
    diffs["windows compared"] = len(X_all)
    return diffs


def _pairs(outputs, present):
    return ((i, (t, present[i])) for i, t in enumerate(outputs))


def _our_key(key: str) -> str | None:
    for theirs, ours in KEY_MAP.items():
        if key.startswith(theirs + "."):
            return ours + key[len(theirs) :]
    return None


# -- saber-sim's side and the tables -----------------------------------------------------------
def saber_runs(data: Path, out: Path, epochs: int, seed: int) -> list[Path]:
    """saber-sim's stgae-kde (``epochs``, ``seed``) and cvm run folders, trained unless finished."""
    runs = []
    for name in ("stgae-kde", "cvm"):
        run = out / f"{name}-seed{seed}"
        resume = (run / CHECKPOINT).exists()  # a run that crashed before its first epoch has a folder only
        train_run(name, data, run, seed=seed, epochs=epochs if name != "cvm" else None, resume=resume)
        runs.append(run)
    return runs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maad-repo", required=True, type=Path, help="checkout of againerju/maad_highway")
    ap.add_argument("--data", default="data/maad", type=Path, help="dataset generated with --maad-export")
    ap.add_argument("--out", default="out/maad_reference", type=Path)
    ap.add_argument("--epochs", type=int, default=250, help="training epochs of both STGAEs (published: 250)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kde", choices=("exact", "sklearn"), default="exact")
    ap.add_argument("--python", default=sys.executable, help="interpreter for MAAD's scripts")
    args = ap.parse_args()
    torch.set_num_threads(1)
    export = args.data / "maad"
    if not (export / "train").is_dir() or not (export / "test").is_dir():
        raise SystemExit(f"{export}: no MAAD export; generate the dataset with --maad-export")
    code, maad_input = args.out / "maad_code", args.out / "maad_input"
    cut = constant_agents(export, maad_input)
    cut_line = f"scenes cut to one agent set for MAAD's code: {len(cut)} ({sum(cut.values())} frames dropped)"
    print(cut_line)
    scratch_copy(args.maad_repo, code, maad_input, args.epochs)
    state_file = code / "reference_state.json"
    state = json.loads(state_file.read_text()) if state_file.exists() else {}
    if state.get("epochs", args.epochs) != args.epochs or state.get("seed", args.seed) != args.seed:
        raise SystemExit(f"{args.out} holds a run with other --epochs/--seed ({state}); choose another --out")
    state.update(epochs=args.epochs, seed=args.seed)

    diffs = equivalence_check(code, args.data, args.seed)
    print("equivalence check (largest absolute differences, MAAD's code vs saber-sim's):")
    for k, v in diffs.items():
        print(f"  {k}: {v:.3g}")

    state = maad_pipeline(code, args.python, args.epochs, args.seed, args.kde, state)
    if state.get("first_nonfinite_epoch"):
        print(
            f"MAAD's training loss turned non-finite in epoch {state['first_nonfinite_epoch']}; "
            f"tested epoch {state['epoch']}"
        )
    runs = saber_runs(args.data, args.out / "runs", args.epochs, args.seed)

    labels = frame_table(read_dataset(args.data, ("test",))["test"])
    exp = code / "experiments" / state["train_run"]
    sources = {
        "maad-code stgae-kde": code / state[f"kde_{args.kde}"],
        "maad-code stgae": exp / state["features_test"],
        "maad-code cvm": code / state["cvm"],
    }
    scores = pd.concat([frame_scores_of(d, maad_input / "test", labels, m, args.seed) for m, d in sources.items()])
    scores_path = args.out / "maad_code_scores.parquet"
    scores.to_parquet(scores_path, index=False)
    result = evaluate(  # MAAD's code scores the frames its windows cover: each measured on its own, as MAAD does
        args.data,
        runs,
        args.out / "eval",
        extra_scores=[scores_path],
        plots=False,
        overwrite=True,
        allow_partial_scores=True,
    )
    own = {m: json.loads((d / "results.json").read_text()) for m, d in sources.items()}
    report = [
        f"MAAD's code ({args.maad_repo}) and saber-sim on {args.data} (preset {read_meta(args.data)['preset']}), "
        f"{args.epochs} epochs, seed {args.seed}, KDE: {args.kde}; MAAD's STGAE tested at epoch {state['epoch']}; "
        + cut_line,
        "",
        "Table 1 (saber-sim's metrics on every run's frame scores):",
        "",
        to_markdown(result["table1"]),
        "MAAD's own evaluation of its runs (src/evaluation.py):",
        "",
        "| run | AUROC | AUPR-Abnormal | AUPR-Normal | FPR@95%TPR |",
        "|---|---|---|---|---|",
        *[
            f"| {m} | {100 * r['auroc']:.1f} | {100 * r['aupr-abnormal']:.1f} | {100 * r['aupr-normal']:.1f} "
            f"| {100 * r['fpr @ 95-tpr']:.1f} |"
            for m, r in own.items()
        ],
        "",
        "Table 3 (AUROC per class, each class's abnormal frames against all normal frames):",
        "",
        to_markdown(result["table3"]),
        "Equivalence check (largest absolute differences): " + ", ".join(f"{k} {v:.3g}" for k, v in diffs.items()),
    ]
    text = "\n".join(report) + "\n"
    print(text)
    (args.out / "maad_reference.md").write_text(text)
    (args.out / "maad_reference.json").write_text(
        json.dumps(
            plain(
                {"state": state, "equivalence": diffs, "cut_scenes": cut, "maad_own_metrics": own, **result["report"]}
            ),
            indent=2,
        )
    )


if __name__ == "__main__":
    sys.exit(run_reporting_errors("maad_reference.py", main))
