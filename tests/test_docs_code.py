"""Every ```python block of README.md and docs/*.md runs (at small budgets).

The blocks of one page run in order in one namespace, in a temporary folder, with big budgets
capped (datasets of at most 64 transitions, 1 training epoch, 16 agent steps, episodes of 10
steps, 1-start evaluations, a tiny ``quick`` sweep, a 64-step comparison), so a block that
names an undefined variable, a wrong import or a wrong argument fails here. A page whose blocks
use names set up on an earlier page (``model``, ``ds``) gets them from :data:`PRELUDE`.

A block preceded by ``<!-- no-test: why -->`` is skipped; only docs/agent.md's constructor
signature is (a listing, not code). docs/api.md is left out: it is generated from the docstrings
and its blocks are signatures.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md"] + [
    p for p in sorted((ROOT / "docs").glob("*.md")) if p.name != "api.md"
]

#: Names the pages below take from the earlier pages of the tour.
PRELUDE = """
import gymnasium as gym
import ccmbrl
from ccmbrl.data import collect
from ccmbrl.losses import ControllabilityLoss
from ccmbrl.models import E2C
from ccmbrl.training import fit

env = gym.make("ccmbrl/PixelPendulum-v1")
ds = collect(env, 64, seed=0)
model = E2C.for_env(env)
"""
#: Pages that use those names, and what each needs beyond them.
NEEDS_PRELUDE = {
    "training.md": "",
    "regulariser.md": "",
    "world-models.md": "",
    # resumes a checkpoint that an earlier run wrote
    "reliability.md": 'fit(model, ds, epochs=1, seed=0, checkpoint="ck.pt")\n',
}

_FENCE = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.M | re.S)


def python_blocks(path: Path) -> list[tuple[int, str]]:
    """``(line number, code)`` of every ```python block not marked ``<!-- no-test ... -->``."""
    text = path.read_text(encoding="utf-8")
    blocks = []
    for m in _FENCE.finditer(text):
        before = text[: m.start()].rstrip().splitlines()
        if before and before[-1].strip().startswith("<!-- no-test"):
            continue
        blocks.append((text.count("\n", 0, m.start()) + 1, m.group(1)))
    return blocks


def test_every_page_with_code_is_collected():
    names = {p.name for p in PAGES if python_blocks(p)}
    assert {"README.md", "planners.md", "custom-envs.md", "quickstart.md"} <= names
    skipped = [p.name for p in PAGES for _ in re.finditer(r"<!-- no-test", p.read_text())]
    assert skipped == ["agent.md"], f"only justified skips: {skipped}"


@pytest.fixture
def small_budgets(monkeypatch, tmp_path):
    """Cap every big number the pages use; restore the registries the pages add to."""
    import gymnasium
    import stable_baselines3.common.evaluation as sb3_eval

    import ccmbrl.compare as compare_mod
    import ccmbrl.data as data_mod
    import ccmbrl.evaluation as ev_mod
    import ccmbrl.sweep as sweep_mod
    import ccmbrl.training as training_mod
    from ccmbrl.agents import MPCAgent
    from ccmbrl.envs import record
    from ccmbrl.models import MODELS

    monkeypatch.chdir(tmp_path)
    real = {
        "make": gymnasium.make, "collect": data_mod.collect, "fit": training_mod.fit,
        "learn": MPCAgent.learn, "evaluate_control": ev_mod.evaluate_control,
        "run_sweep": sweep_mod.run_sweep, "compare": compare_mod.compare,
        "evaluate_policy": sb3_eval.evaluate_policy,
    }  # fmt: skip

    def make(env_id, *args, **kwargs):
        kwargs.setdefault("max_episode_steps", 10)
        return real["make"](env_id, *args, **kwargs)

    def collect(env, n, *args, **kwargs):
        return real["collect"](env, min(int(n), 64), *args, **kwargs)

    def fit(model, dataset, *args, **kwargs):
        kwargs["epochs"] = 1
        return real["fit"](model, dataset, *args, **kwargs)

    def learn(self, total_timesteps, *args, **kwargs):
        return real["learn"](self, min(int(total_timesteps), 16), *args, **kwargs)

    def evaluate_control(*args, **kwargs):
        kwargs["n_starts"], kwargs["steps"] = 1, min(kwargs.get("steps") or 5, 5)
        return real["evaluate_control"](*args, **kwargs)

    def run_sweep(*args, **kwargs):
        kwargs.update(workers=1, progress_bar=False, verbose=0)
        return real["run_sweep"](*args, **kwargs)

    def compare(env_id="ccmbrl/PixelPendulum-v1", total_timesteps=20_000, **kwargs):
        kwargs["n_eval_episodes"] = 1
        return real["compare"](env_id, min(int(total_timesteps), 64), **kwargs)

    def evaluate_policy(model, env, n_eval_episodes=10, *args, **kwargs):
        return real["evaluate_policy"](model, env, min(int(n_eval_episodes), 2), *args, **kwargs)

    monkeypatch.setattr(gymnasium, "make", make)
    monkeypatch.setattr(data_mod, "collect", collect)
    monkeypatch.setattr(training_mod, "fit", fit)
    monkeypatch.setattr(MPCAgent, "learn", learn)
    monkeypatch.setattr(ev_mod, "evaluate_control", evaluate_control)
    monkeypatch.setattr(sweep_mod, "run_sweep", run_sweep)
    monkeypatch.setattr(compare_mod, "compare", compare)
    monkeypatch.setattr(sb3_eval, "evaluate_policy", evaluate_policy)
    tiny = dict(n_train=64, n_eval_data=32, epochs_base=1, epochs_finetune=1, n_starts=1,
                eval_steps=3, n_pred=2, k_max=3)  # fmt: skip
    monkeypatch.setattr(sweep_mod.config, "QUICK", tiny)  # what make_config(quick=True) reads
    # the env records hold every sampler, renderer and task a page registers
    registries = [gymnasium.registry, MODELS, record._RECORDS]
    saved = [dict(r) for r in registries]
    yield
    for registry, before in zip(registries, saved):
        registry.clear()
        registry.update(before)


@pytest.mark.parametrize("page", [p for p in PAGES if python_blocks(p)], ids=lambda p: p.name)
def test_page_code_runs(page, small_budgets):
    import matplotlib

    matplotlib.use("Agg")
    ns: dict = {"__name__": f"docs_{page.stem}"}
    if page.name in NEEDS_PRELUDE:
        exec(compile(PRELUDE + NEEDS_PRELUDE[page.name], "<prelude>", "exec"), ns)
    for line, code in python_blocks(page):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # e.g. learn() at a capped budget never trains
            try:
                exec(compile(code, f"{page.relative_to(ROOT)}:{line}", "exec"), ns)
            except Exception as err:
                raise AssertionError(
                    f"the ```python block at {page.relative_to(ROOT)}:{line} fails: "
                    f"{type(err).__name__}: {err}"
                ) from err
