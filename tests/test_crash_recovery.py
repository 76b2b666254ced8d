"""Issue 11, crashes: killed saves leave the previous file intact; killed training resumes to the
weights of an uninterrupted run.

The crash test runs one helper process (imports paid once) that forks a child per attempt —
``agent.save`` in a loop, ``TransitionDataset.save`` in a loop, ``fit(checkpoint=..., resume=...)``
— and SIGKILLs it after a random delay; after every kill it loads what is on disk.
"""

from __future__ import annotations

import json
import random
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import tiny_dataset

import ccmbrl  # noqa: F401
from ccmbrl import cli
from ccmbrl.data import TransitionDataset
from ccmbrl.losses import ControllabilityLoss
from ccmbrl.models import E2C, WorldModel
from ccmbrl.training import fit

SHAPE = (2, 16, 16)
BOX = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
ROOT = Path(__file__).resolve().parents[1]


def _tiny(n: int = 24) -> TransitionDataset:
    return tiny_dataset(n)


def _model() -> E2C:
    torch.manual_seed(0)
    return E2C(SHAPE, 1)


def _params(model) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in model.parameters()])


# -- resume, in process ----------------------------------------------------------------------------
def test_resume_reaches_the_uninterrupted_weights(tmp_path):
    def run(**kwargs):
        plugin = ControllabilityLoss(beta="auto", target=5.0, beta_lr=0.05)
        model = _model()
        hist = fit(model, _tiny(), plugins=[plugin], epochs=4, batch_size=8, seed=3, **kwargs)
        return model, hist, plugin

    ref, ref_hist, ref_plugin = run()
    ck = tmp_path / "ck.pt"
    # "killed" after epoch 2: the callback stops the run, the checkpoint holds epoch 2
    run(checkpoint=ck, callback=lambda epoch, metrics, model: epoch < 2)
    resumed, hist, plugin = run(resume=ck)  # checkpoint defaults to the resume file
    assert torch.equal(_params(resumed), _params(ref))
    assert [h["epoch"] for h in hist] == [1.0, 2.0, 3.0, 4.0]
    assert [h["train/loss"] for h in hist] == [h["train/loss"] for h in ref_hist]
    assert plugin.beta == ref_plugin.beta > 0  # the auto-β dual variable was restored
    assert torch.equal(_params(WorldModel.load(ck)), _params(ref))
    # resuming a finished run trains no more
    again, hist2, _ = run(resume=ck)
    assert torch.equal(_params(again), _params(ref)) and len(hist2) == 4


def test_resume_refuses_other_settings_and_plain_model_files(tmp_path):
    ck = tmp_path / "ck.pt"
    fit(_model(), _tiny(), epochs=1, batch_size=8, seed=0, checkpoint=ck)
    with pytest.raises(ValueError, match="batch_size: saved 8, now 12"):
        fit(_model(), _tiny(), epochs=2, batch_size=12, seed=0, resume=ck)
    with pytest.raises(ValueError, match="n: saved 24, now 20"):
        fit(_model(), _tiny(20), epochs=2, batch_size=8, seed=0, resume=ck)
    with pytest.raises(ValueError, match="resume with the same model"):
        fit(E2C(SHAPE, 1, architecture="auto"), _tiny(), epochs=2, batch_size=8, seed=0, resume=ck)
    plain = _model().save(tmp_path / "plain.pt")
    with pytest.raises(ValueError, match="no training state.*init_from"):
        fit(_model(), _tiny(), epochs=2, resume=plain)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        fit(_model(), _tiny(), epochs=2, resume=tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="not both"):
        fit(_model(), _tiny(), epochs=2, resume=ck, init_from=plain)


def test_cli_train_resume_continues_to_the_uninterrupted_weights(tmp_path, capsys):
    def train(*extra):
        argv = [
            "train",
            "--env",
            "ccmbrl/PixelPendulum-v1",
            "--model",
            "E2C",
            "--n",
            "48",
            "--batch-size",
            "16",
            "--tensorboard-log",
            str(tmp_path / "runs"),
            "-q",
            *extra,
        ]  # fmt: skip  (E2C: one fit; FrameAE's final save after its dynamics stage is a model)
        assert cli.main(argv) == 0, capsys.readouterr().err

    train("--epochs", "3", "--out", str(tmp_path / "ref.pt"))
    train("--epochs", "2", "--out", str(tmp_path / "m.pt"))  # stands for a run killed after 2
    train("--epochs", "3", "--out", str(tmp_path / "m.pt"), "--resume")
    ref = WorldModel.load(tmp_path / "ref.pt")
    assert torch.equal(_params(WorldModel.load(tmp_path / "m.pt")), _params(ref))


def test_cli_resume_without_a_checkpoint_is_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["train", "--env", "ccmbrl/PixelPendulum-v1", "--out", str(tmp_path / "m.pt"),
                  "--resume"])  # fmt: skip
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "--resume: no checkpoint at" in err and "Traceback" not in err


# -- kills -----------------------------------------------------------------------------------------
HELPER = textwrap.dedent(
    """
    import json, os, random, signal, sys, time
    from pathlib import Path
    import numpy as np, torch
    torch.set_num_threads(1)
    import gymnasium as gym
    import ccmbrl
    from ccmbrl.agents import MPCAgent
    from ccmbrl.data import TransitionDataset
    from ccmbrl.losses import ControllabilityLoss
    from ccmbrl.models import E2C, WorldModel
    from ccmbrl.training import fit

    work, rng, kills = Path(sys.argv[1]), random.Random(int(sys.argv[2])), int(sys.argv[3])
    report = {}

    def killed(fn, low, high):
        '''Run fn in a forked child, SIGKILL it after a random delay: was it still running?'''
        pid = os.fork()
        if pid == 0:
            try:
                fn()
            finally:
                os._exit(0)
        time.sleep(rng.uniform(low, high))
        os.kill(pid, signal.SIGKILL)
        _, status = os.waitpid(pid, 0)
        return os.WIFSIGNALED(status)

    def leftovers(folder, keep):
        return sorted(p.name for p in folder.iterdir() if p.name not in keep)

    # agent.save ---------------------------------------------------------------------------------
    agent = MPCAgent("E2C", gym.make("ccmbrl/PixelPendulum-v1"), horizon=2, seed=0, device="cpu",
                     planner_kwargs=dict(num_samples=8, num_elites=2, iterations=1))
    zip_path = work / "agent.zip"
    agent.save(zip_path)
    ref = {k: v.clone() for k, v in agent.policy.state_dict().items()}

    def save_agents():
        k = 0
        while True:
            k += 1
            agent.num_timesteps = k
            agent.save(zip_path)

    rows = []
    for _ in range(kills):
        was_killed = killed(save_agents, 0.05, 0.5)
        loaded = MPCAgent.load(zip_path, device="cpu")  # raises if the zip is damaged
        same = all(torch.equal(v, ref[k]) for k, v in loaded.policy.state_dict().items())
        rows.append(dict(killed=was_killed, same=same, version=loaded.num_timesteps))
    agent.save(zip_path)
    report["agent"] = dict(rows=rows, leftovers=leftovers(work, {"agent.zip"}))

    # TransitionDataset.save ---------------------------------------------------------------------
    def dataset(n):
        obs = torch.full((n, 2, 32, 32), n % 251, dtype=torch.uint8)
        return TransitionDataset.from_tensors(
            obs=obs, action=torch.full((n, 1), float(n)), next_obs=obs,
            observation_space=gym.spaces.Box(0, 255, (2, 32, 32), np.uint8),
            action_space=gym.spaces.Box(-2.0, 2.0, (1,), np.float32))

    a, b = dataset(3000), dataset(3001)
    ds_path = work / "data"
    a.save(ds_path)

    def save_datasets():
        k = 0
        while True:
            (b if k % 2 == 0 else a).save(ds_path)
            k += 1

    rows = []
    for _ in range(kills):
        was_killed = killed(save_datasets, 0.02, 0.4)
        ds = TransitionDataset.load(ds_path)  # verifies every checksum
        n = len(ds)
        whole = n in (3000, 3001) and bool((ds.obs == n % 251).all())
        whole = whole and bool((ds.action == float(n)).all())
        rows.append(dict(killed=was_killed, whole=whole, n=n))
    a.save(ds_path)
    report["dataset"] = dict(
        rows=rows,
        leftovers=leftovers(work, {"agent.zip", "data"}),
        versions=len(leftovers(ds_path, {"ccmbrl_dataset.json"})),
    )

    # fit(checkpoint=...) and resume -------------------------------------------------------------
    g = torch.Generator().manual_seed(0)
    obs = torch.randint(0, 256, (24, 2, 16, 16), dtype=torch.uint8, generator=g)
    data = TransitionDataset.from_tensors(
        obs=obs, action=torch.rand(24, 1, generator=g) * 4 - 2, next_obs=obs.roll(1, 0),
        observation_space=gym.spaces.Box(0, 255, (2, 16, 16), np.uint8),
        action_space=gym.spaces.Box(-2.0, 2.0, (1,), np.float32))
    epochs, ck = 12, work / "ck.pt"

    def train(resume):
        torch.manual_seed(0)
        model = E2C((2, 16, 16), 1)
        fit(model, data, plugins=[ControllabilityLoss(beta=0.1)], epochs=epochs, batch_size=8,
            seed=1, checkpoint=ck, resume=ck if resume and ck.exists() else None)
        return model

    reference = torch.cat([p.detach().flatten() for p in train(False).parameters()])
    ck.unlink()
    rows = []
    for _ in range(kills):
        was_killed = killed(lambda: train(True), 0.05, 0.6)
        state = None
        if ck.exists():
            payload = torch.load(ck, weights_only=True)
            WorldModel.load(ck)  # intact and loadable after every kill
            state = payload["training_state"]["epoch"]
        rows.append(dict(killed=was_killed, epoch=state))
    final = torch.cat([p.detach().flatten() for p in train(True).parameters()])
    report["fit"] = dict(
        rows=rows,
        equal=bool(torch.equal(final, reference)),
        max_diff=float((final - reference).abs().max()),
        leftovers=leftovers(work, {"agent.zip", "data", "ck.pt"}),
    )
    print(json.dumps(report))
    """
)


def test_killed_saves_keep_the_previous_file_and_killed_training_resumes(tmp_path):
    seed, kills = random.randrange(10**6), 4
    proc = subprocess.run(
        [sys.executable, "-c", HELPER, str(tmp_path), str(seed), str(kills)],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=ROOT,
    )
    assert proc.returncode == 0, f"seed {seed}: {proc.stderr[-3000:]}"
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    msg = f"seed {seed}: {json.dumps(report)}"

    agent = report["agent"]
    assert all(r["same"] for r in agent["rows"]), msg  # every kill: a whole, loadable zip
    assert sum(r["killed"] for r in agent["rows"]) >= kills - 1, msg  # killed mid-loop
    assert agent["leftovers"] == [], msg  # temporaries of killed saves were removed

    dataset = report["dataset"]
    assert all(r["whole"] for r in dataset["rows"]), msg
    assert dataset["leftovers"] == [] and dataset["versions"] == 1, msg

    fitted = report["fit"]
    assert fitted["equal"], msg  # killed runs resumed to the uninterrupted weights, bit for bit
    assert fitted["leftovers"] == [], msg
    epochs = [r["epoch"] for r in fitted["rows"] if r["epoch"] is not None]
    assert epochs == sorted(epochs), msg  # every resume went on from the last checkpoint
