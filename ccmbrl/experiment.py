"""One experiment as a typed spec, and one runner built from small public steps.

An :class:`ExperimentSpec` names everything one run of the pipeline needs — the env, the data,
the world model and its recipe, the controllability regulariser, the planner, the evaluation
protocol and the seeds — as plain dataclasses with defaults, and round-trips to JSON
(:meth:`ExperimentSpec.to_dict` / :meth:`ExperimentSpec.from_dict`; ``ccmbrl run SPEC.json``).
:func:`run` is the whole pipeline for each seed::

    env = make_env(spec)
    ds = make_dataset(spec, env, seed=s)
    model = build_model(spec, env, seed=s)
    train(spec, model, model_dataset(spec, ds, env), seed=s)
    row = score(spec, model, env, seed=s)

and every entry point that needs only part of it (``ccmbrl demo``, the sweep's cached cells,
``benchmarks/bench_control.py``, the lab notebook) calls the same steps, so a number means the
same thing wherever it is printed.

>>> spec = ExperimentSpec(
...     env=EnvSpec("ccmbrl/PixelPendulum-v1", {"dt": 0.1}),
...     data=DataSpec(n=15_000),
...     model=ModelSpec("FrameAE"),
...     planner=PlannerSpec("icem"),
...     protocol=ProtocolSpec("pendulum-swingup", n_starts=10, steps=50),
... )
>>> ExperimentSpec.from_dict(spec.to_dict()) == spec
True
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

__all__ = [
    "EPISODES",
    "ORACLE",
    "RANDOM",
    "ControllabilitySpec",
    "DataSpec",
    "EnvSpec",
    "ExperimentResult",
    "ExperimentSpec",
    "ModelSpec",
    "PlannerSpec",
    "ProtocolSpec",
    "ValueSpec",
    "build_model",
    "build_planner",
    "evaluate",
    "fit_terminal_value",
    "latent_fn",
    "make_controller",
    "make_dataset",
    "make_env",
    "model_dataset",
    "probe",
    "refit_dynamics",
    "resolve_protocol",
    "run",
    "score",
    "spec_from_argv",
    "spec_parser",
    "train",
    "trained_model",
    "variants_from_args",
]

#: ``ProtocolSpec.name`` of Gymnasium's own episodes: episode ``i`` starts at
#: ``env.reset(seed=seed + i)`` and runs until the env terminates or truncates (or ``steps``);
#: scored by the env's return. The protocol of envs without one in ``PROTOCOLS``.
EPISODES = "episodes"
#: ``ModelSpec.name`` of the true dynamics (:class:`ccmbrl.planning.StateOracle`), not trained.
ORACLE = "oracle"
#: ``ModelSpec.name`` of uniform random actions (:class:`ccmbrl.evaluation.RandomController`).
RANDOM = "random"
#: What a model observes: the env's frames, the oracle's true state (``StateOracle.state_dataset``:
#: the base env's own state observation) or :func:`ccmbrl.evaluation.state_features` of the
#: true state (each angle as cos/sin; any env with a state sampler).
OBSERVATIONS = ("pixels", "state", "features")
#: Planning objectives: the return the model's reward head predicts, or the protocol's latent
#: quadratic cost around the goal image's latent.
OBJECTIVES = ("return", "quadratic")
SAMPLERS = ("uniform", "rollout")
CRITERIA = ("log_det", "log_min_eig")
#: Episodes per row of the ``episodes`` protocol when ``n_starts`` is left out.
DEFAULT_EPISODES = 5


# -- checks ------------------------------------------------------------------------------------
def _count(value: Any, name: str, example: str, *, none: bool = True, zero: bool = False) -> None:
    """Refuse anything but a whole number >= 1 (>= 0 with ``zero``; ``None`` with ``none``)."""
    if value is None and none:
        return
    low = 0 if zero else 1
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        tail = " (or null for the default)" if none else ""
        raise ValueError(f"{name}={value!r} must be a whole number >= {low}, e.g. {example}{tail}")


def _choice(value: Any, name: str, choices: Sequence[str]) -> None:
    if value not in choices:
        raise ValueError(f"{name}={value!r} is unknown: choose one of {sorted(choices)}")


def _mapping(value: Any, name: str) -> None:
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        raise ValueError(f"{name}={value!r} must be a mapping of names to values, e.g. {{}}")


def _seed(value: Any, name: str) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer))):
        raise ValueError(f"{name}={value!r} must be a whole number (or null for the run's seed)")


def _number(value: Any, name: str, example: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f"{name}={value!r} must be a finite number, e.g. {example}")


class _Section:
    """JSON round trip of one spec section (a dataclass of plain values)."""

    #: Nested sections by field name.
    _sections: ClassVar[dict[str, type[_Section]]] = {}

    def to_dict(self) -> dict[str, Any]:
        """The section as JSON-serialisable plain values.

        :return: a dict with one key per field
        """
        return json.loads(json.dumps(dataclasses.asdict(self)))  # tuples become lists, as JSON

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "") -> Any:
        """The section from :meth:`to_dict`'s dict; unknown keys are refused.

        :param data: the mapping (missing keys keep their defaults)
        :param where: the section's path, for messages (e.g. ``"model"``)
        :return: the section
        """
        where = where or cls.__name__
        if not isinstance(data, Mapping):
            raise ValueError(
                f"{where} must be a JSON object of its fields, not {data!r}: write e.g. "
                f"{json.dumps(cls().to_dict())}"
            )
        known = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
        for key in data:
            if key not in known:
                close = difflib.get_close_matches(str(key), known, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
                raise ValueError(
                    f"unknown key {key!r} in {where}{hint}: the known keys are {known}"
                )
        values = dict(data)
        for name, section in cls._sections.items():
            if values.get(name) is not None and not isinstance(values[name], section):
                values[name] = section.from_dict(values[name], f"{where}.{name}")
        return cls(**values)

    @classmethod
    def from_json(cls, text: str) -> Any:
        """The section from a JSON object (an argparse ``type=``).

        :param text: JSON text
        :return: the section
        """
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"{text!r} is not JSON ({err.msg}): write a JSON object") from None
        return cls.from_dict(data)


# -- the spec ----------------------------------------------------------------------------------
@dataclass
class EnvSpec(_Section):
    """The pixel env of an experiment.

    :param id: a registered Gymnasium id (e.g. one of the five ``ccmbrl/Pixel*`` envs)
    :param kwargs: ``gym.make`` keyword arguments (the pendulum at the paper's time step:
        ``{"dt": 0.1}``)
    """

    id: str = "ccmbrl/PixelPendulum-v1"
    kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not self.id:
            raise ValueError(f"env.id={self.id!r} must be a Gymnasium id such as "
                             "'ccmbrl/PixelPendulum-v1'")  # fmt: skip
        _mapping(self.kwargs, "env.kwargs")
        self.kwargs = dict(self.kwargs)


@dataclass
class DataSpec(_Section):
    """The transitions a model trains on (:func:`ccmbrl.data.collect`).

    :param n: training transitions
    :param sampler: ``"uniform"`` (start states over the state box) or ``"rollout"``
    :param seed: seed of the training data (``None``: the run's seed)
    :param held_out: held-out transitions for probes (0: none)
    :param held_out_seed: their seed (``None``: the training data's seed + 1)
    """

    n: int = 15_000
    sampler: str = "uniform"
    seed: int | None = None
    held_out: int = 0
    held_out_seed: int | None = None

    def __post_init__(self) -> None:
        _count(self.n, "data.n", "15000", none=False)
        _choice(self.sampler, "data.sampler", SAMPLERS)
        _seed(self.seed, "data.seed")
        _count(self.held_out, "data.held_out", "2000", none=False, zero=True)
        _seed(self.held_out_seed, "data.held_out_seed")


@dataclass
class ModelSpec(_Section):
    """The world model and its recipe overrides (``None``: the model's recipe,
    :meth:`ccmbrl.models.WorldModel.recipe_stages`).

    :param name: a registered world model (``ccmbrl.models.MODELS``), ``"oracle"`` (the true
        dynamics, untrained) or ``"random"`` (uniform random actions, no model)
    :param kwargs: constructor arguments (over the env task's ``task_defaults``)
    :param observation: what the model sees: ``"pixels"``, ``"state"`` (the oracle's true
        state) or ``"features"`` (the true state with angles as cos/sin)
    :param epochs: epochs of the recipe's first stage
    :param dynamics_epochs: epochs of its ``"dynamics"`` stage (decoupled models, e.g. FrameAE)
    :param batch_size: batch size of the first stage
    :param lr: learning rate of the first stage
    """

    name: str = "FrameAE"
    kwargs: dict[str, Any] = field(default_factory=dict)
    observation: str = "pixels"
    epochs: int | None = None
    dynamics_epochs: int | None = None
    batch_size: int | None = None
    lr: float | None = None

    def __post_init__(self) -> None:
        from ccmbrl.models import MODELS

        known = [*MODELS, ORACLE, RANDOM]
        if self.name not in known:
            close = difflib.get_close_matches(str(self.name), known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(f"model.name={self.name!r} is unknown{hint}: choose one of {known}")
        _mapping(self.kwargs, "model.kwargs")
        self.kwargs = dict(self.kwargs)
        _choice(self.observation, "model.observation", OBSERVATIONS)
        _count(self.epochs, "model.epochs", "15")
        _count(self.dynamics_epochs, "model.dynamics_epochs", "60")
        _count(self.batch_size, "model.batch_size", "128")
        if self.lr is not None:
            _number(self.lr, "model.lr", "1e-3")
            if self.lr <= 0:
                raise ValueError(f"model.lr={self.lr!r} must be > 0, e.g. 1e-3 (or null)")


@dataclass
class ControllabilitySpec(_Section):
    """The controllability regulariser, :class:`ccmbrl.losses.ControllabilityLoss`.

    :param beta: its weight β >= 0 (0: measured and logged, no gradient), or ``"auto"``
    :param criterion: ``"log_det"`` (ln det W) or ``"log_min_eig"`` (ln λ_min W)
    :param kwargs: further ``ControllabilityLoss`` arguments (``eps``, ``target``, …)
    """

    beta: float | str = 0.0
    criterion: str = "log_det"
    kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from ccmbrl.losses import check_beta

        try:
            self.beta = check_beta(self.beta, allow_auto=True)
        except (TypeError, ValueError) as err:
            raise ValueError(f"controllability.beta={self.beta!r}: {err}") from None
        _choice(self.criterion, "controllability.criterion", CRITERIA)
        _mapping(self.kwargs, "controllability.kwargs")
        self.kwargs = dict(self.kwargs)


@dataclass
class ValueSpec(_Section):
    """A learned terminal value for the planner (:func:`ccmbrl.planning.fit_value`): fitted on
    the training data's transitions after the model is trained, added to the ``"return"``
    objective at the end of every plan.

    :param discount: the value's discount γ in (0, 1)
    :param steps: gradient steps of its fit
    :param kwargs: further ``fit_value`` arguments (``batch_size``, ``lr``, ``tau``, ``hidden``,
        ``candidates``, …)
    """

    discount: float = 0.99
    steps: int = 20_000
    kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if (
            isinstance(self.discount, bool)
            or not isinstance(self.discount, (int, float))
            or not (0.0 < float(self.discount) < 1.0)
        ):
            raise ValueError(f"value.discount={self.discount!r} must be in (0, 1), e.g. 0.99")
        _count(self.steps, "value.steps", "20000", none=False)
        _mapping(self.kwargs, "value.kwargs")
        self.kwargs = dict(self.kwargs)
        for key in ("discount", "steps"):
            if key in self.kwargs:
                raise ValueError(f"value.kwargs has {key!r}: set value.{key} instead")
        if "seed" in self.kwargs:
            raise ValueError("value.kwargs has 'seed': the run's seed seeds the value's fit")


@dataclass
class PlannerSpec(_Section):
    """The planner (:func:`ccmbrl.planning.make_planner`).

    :param name: a registered planner (``ccmbrl.planning.PLANNERS``: ``"icem"``, ``"cem"``, …)
    :param horizon: planning horizon in steps (``None``: the task's, through
        :func:`ccmbrl.planning.resolve_horizon`)
    :param kwargs: further planner arguments (``num_samples``, ``iterations``, …)
    :param seed: the planner's seed (``None``: the run's seed)
    """

    name: str = "icem"
    horizon: int | None = None
    kwargs: dict[str, Any] = field(default_factory=dict)
    seed: int | None = None

    def __post_init__(self) -> None:
        from ccmbrl.planning import PLANNERS
        from ccmbrl.planning.horizon import check_horizon

        _choice(self.name, "planner.name", list(PLANNERS))
        if self.horizon is not None:
            try:
                self.horizon = check_horizon(self.horizon)
            except ValueError as err:
                raise ValueError(f"planner.horizon: {err}") from None
        _mapping(self.kwargs, "planner.kwargs")
        self.kwargs = dict(self.kwargs)
        for key in ("horizon", "seed"):
            if key in self.kwargs:
                raise ValueError(
                    f"planner.kwargs has {key!r}={self.kwargs[key]!r}: set planner.{key} instead"
                )
        _seed(self.seed, "planner.seed")


@dataclass
class ProtocolSpec(_Section):
    """How a controller is scored (:func:`ccmbrl.evaluation.evaluate_controller`).

    :param name: a key of :data:`ccmbrl.evaluation.PROTOCOLS`, ``"episodes"`` (Gymnasium's own
        starts, scored by return) or ``None`` (the one the env's record names,
        :func:`ccmbrl.evaluation.default_protocol`; ``"episodes"`` where it names none)
    :param n_starts: start states (episodes) per row (``None``: the protocol's; episodes: 5)
    :param steps: steps per episode (``None``: the protocol's; episodes: until the env ends)
    :param objective: what the planner minimises: ``"return"`` (minus the predicted return) or
        ``"quadratic"`` (the protocol's latent goal cost)
    :param seed: seed of the start states (``None``: the run's seed)
    :param state_Q: weight of the original-space state cost
    :param state_R: weight of the original-space action cost
    """

    name: str | None = None
    n_starts: int | None = None
    steps: int | None = None
    objective: str = "return"
    seed: int | None = None
    state_Q: float = 1.0
    state_R: float = 0.01

    def __post_init__(self) -> None:
        from ccmbrl.evaluation import PROTOCOLS

        if self.name is not None:
            _choice(self.name, "protocol.name", [*PROTOCOLS, EPISODES])
        _count(self.n_starts, "protocol.n_starts", "10")
        _count(self.steps, "protocol.steps", "50")
        _choice(self.objective, "protocol.objective", OBJECTIVES)
        _seed(self.seed, "protocol.seed")
        _number(self.state_Q, "protocol.state_Q", "1.0")
        _number(self.state_R, "protocol.state_R", "0.01")


#: The spec's sections that may be ``None`` (off).
_OPTIONAL_SECTIONS = ("controllability", "value")


@dataclass
class ExperimentSpec(_Section):
    """One experiment: env, data, model and recipe, regulariser, planner, protocol, seeds.

    :param env: the pixel env
    :param data: the training (and held-out) transitions
    :param model: the world model and its recipe overrides
    :param controllability: the controllability regulariser (``None``: no loss plugin)
    :param value: a learned terminal value for the planner (``None``: plan on the predicted
        return within the horizon only)
    :param planner: the planner
    :param protocol: how the controller is scored
    :param seeds: one row per seed: of the data, the model's initialisation and training, and
        (unless their sections set their own) the planner and the start states
    :param probe: also report the held-out probe R² of the latent (needs ``data.held_out``)
    :param name: a label for the result
    """

    env: EnvSpec = field(default_factory=EnvSpec)
    data: DataSpec = field(default_factory=DataSpec)
    model: ModelSpec = field(default_factory=ModelSpec)
    controllability: ControllabilitySpec | None = None
    value: ValueSpec | None = None
    planner: PlannerSpec = field(default_factory=PlannerSpec)
    protocol: ProtocolSpec = field(default_factory=ProtocolSpec)
    seeds: list[int] = field(default_factory=lambda: [0])
    probe: bool = False
    name: str = ""

    _sections: ClassVar[dict[str, type[_Section]]] = {
        "env": EnvSpec,
        "data": DataSpec,
        "model": ModelSpec,
        "controllability": ControllabilitySpec,
        "value": ValueSpec,
        "planner": PlannerSpec,
        "protocol": ProtocolSpec,
    }

    def __post_init__(self) -> None:
        for key, section in self._sections.items():
            value = getattr(self, key)
            if isinstance(value, Mapping):
                setattr(self, key, section.from_dict(value, key))
            elif not isinstance(value, section) and not (
                value is None and key in _OPTIONAL_SECTIONS
            ):
                raise ValueError(f"{key}={value!r} must be a {section.__name__} (or its dict)")
        seeds = [self.seeds] if isinstance(self.seeds, (int, np.integer)) else self.seeds
        if isinstance(seeds, (str, bytes)) or not isinstance(seeds, Sequence) or not seeds:
            raise ValueError(f"seeds={self.seeds!r} must be a non-empty list of whole numbers, "
                             "e.g. [0, 1, 2]")  # fmt: skip
        for s in seeds:
            _seed(s, "seeds[]")
        self.seeds = [int(s) for s in seeds]
        if not isinstance(self.probe, bool):
            raise ValueError(f"probe={self.probe!r} must be true or false")
        if self.probe and self.data.held_out == 0:
            raise ValueError("probe=True needs held-out data: set data.held_out, e.g. 2000")
        if not isinstance(self.name, str):
            raise ValueError(f"name={self.name!r} must be a string")

    @property
    def seed(self) -> int:
        """The seed of a one-seed spec (steps run at one seed; pass ``seed=`` for the others).

        :return: ``seeds[0]``
        """
        if len(self.seeds) != 1:
            raise ValueError(
                f"the spec has seeds {self.seeds}: pass seed= to run a step at one of them, or "
                "use run(spec) for all"
            )
        return self.seeds[0]

    def replace(self, **changes: Any) -> ExperimentSpec:
        """A copy with fields replaced; a section may be given as a dict of its changed fields.

        :param changes: e.g. ``model={"epochs": 1}`` or ``seeds=[3]``
        :return: the new spec
        """
        for key, value in list(changes.items()):
            current = getattr(self, key, None)
            if key in self._sections and isinstance(value, Mapping) and current is not None:
                changes[key] = self._sections[key].from_dict({**current.to_dict(), **value}, key)
        return dataclasses.replace(self, **changes)

    def override(self, *settings: str) -> ExperimentSpec:
        """A copy with ``SECTION.FIELD=VALUE`` settings applied (values are JSON, else strings).

        :param settings: e.g. ``"model.epochs=10"``, ``'model.kwargs={"blur": 0}'``, ``"seeds=[1]"``
        :return: the new spec
        """
        data = self.to_dict()
        for item in settings:
            key, sep, text = item.partition("=")
            if not sep or not key:
                raise ValueError(f"{item!r} is not SECTION.FIELD=VALUE: write e.g. model.epochs=10")
            try:
                value = json.loads(text)
            except json.JSONDecodeError:
                value = text
            *path, last = key.split(".")
            node = data
            for part in path:
                if part not in node:
                    raise ValueError(f"unknown key {part!r} in {item!r}: the known keys are "
                                     f"{list(node)}")  # fmt: skip
                if node[part] is None:  # an unset optional section (controllability, value)
                    node[part] = {}
                node = node[part]
                if not isinstance(node, dict):
                    raise ValueError(f"{key!r} in {item!r} is not a section: set {part}=VALUE")
            node[last] = value
        return ExperimentSpec.from_dict(data, "spec")

    def save(self, path: str | os.PathLike) -> Path:
        """Write the spec as JSON, atomically.

        :param path: the file
        :return: the path
        """
        from ccmbrl._atomic import atomic_write_text

        atomic_write_text(Path(path), json.dumps(self.to_dict(), indent=1) + "\n")
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> ExperimentSpec:
        """Read a spec written by :meth:`save` (or by hand).

        :param path: a JSON file
        :return: the spec
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no spec file at {str(path)!r}: write one with "
                                    "ExperimentSpec(...).save(path)")  # fmt: skip
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as err:
            raise ValueError(f"{str(path)!r} is not JSON ({err.msg} at line {err.lineno}): "
                             "fix the file") from None  # fmt: skip
        return cls.from_dict(data, "spec")


@dataclass
class ExperimentResult:
    """What :func:`run` returns: the spec and one result row per seed.

    :param spec: the spec that was run
    :param rows: per seed: ``seed``, the scores (``time_in_goal``, ``return``, ``mpc_cost`` and
        their ``*_per_start`` lists for a protocol; ``return``, ``return_per_start`` and
        ``lengths`` for episodes), ``ms_per_action``, ``horizon``, ``collect_s``, ``train_s``,
        and ``probe_r2`` / ``probe_r2_linear`` when asked
    """

    spec: ExperimentSpec
    rows: list[dict[str, Any]]

    def mean(self, key: str) -> float:
        """The mean of one score over the seeds.

        :param key: e.g. ``"time_in_goal"`` or ``"return"``
        :return: the mean
        """
        values = [r[key] for r in self.rows if key in r]
        if not values:
            raise ValueError(f"no row has {key!r}: the rows have {sorted(self.rows[0])}")
        return float(np.mean(values))

    def to_dict(self) -> dict[str, Any]:
        """The result as JSON-serialisable values.

        :return: ``{"spec", "rows"}``
        """
        return {"spec": self.spec.to_dict(), "rows": json.loads(json.dumps(self.rows))}

    def save(self, path: str | os.PathLike) -> Path:
        """Write :meth:`to_dict` as JSON, atomically (never half a file).

        :param path: the file
        :return: the path
        """
        from ccmbrl._atomic import atomic_write_text

        atomic_write_text(Path(path), json.dumps(self.to_dict(), indent=1) + "\n")
        return Path(path)


# -- the steps ---------------------------------------------------------------------------------
def _at(spec: ExperimentSpec, seed: int | None) -> int:
    return spec.seed if seed is None else int(seed)


def make_env(spec: ExperimentSpec) -> gym.Env:
    """The spec's env: ``gym.make(spec.env.id, **spec.env.kwargs)``.

    :param spec: the spec
    :return: the env (close it when done)
    """
    import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids, also in a fresh worker)

    if spec.env.id not in gym.registry:
        close = difflib.get_close_matches(spec.env.id, list(gym.registry), n=3, cutoff=0.5)
        pixel = sorted(k for k in gym.registry if k.startswith("ccmbrl/"))
        hint = f" (closest: {', '.join(close)})" if close else ""
        raise ValueError(f"env.id={spec.env.id!r} is not registered{hint}: use one of {pixel}, "
                         "or register your own (docs/custom-envs.md)")  # fmt: skip
    try:
        return gym.make(spec.env.id, **spec.env.kwargs)
    except TypeError as err:
        raise ValueError(
            f"env.kwargs={spec.env.kwargs!r} are not arguments of {spec.env.id} ({err}): drop them"
        ) from None


def make_dataset(
    spec: ExperimentSpec,
    env: gym.Env | None = None,
    *,
    split: str = "train",
    seed: int | None = None,
    progress_bar: bool = False,
) -> Any:
    """The spec's transitions (:func:`ccmbrl.data.collect` with ``data.n`` / ``data.sampler``).

    :param spec: the spec
    :param env: the env (default: :func:`make_env`, closed afterwards)
    :param split: ``"train"`` (``data.n`` at ``data.seed``) or ``"held_out"`` (``data.held_out``
        at ``data.held_out_seed``)
    :param seed: the run's seed (default: the spec's one seed)
    :param progress_bar: show a progress bar
    :return: a ``TransitionDataset``
    """
    from ccmbrl.data import collect

    _choice(split, "split", ("train", "held_out"))
    data = spec.data
    data_seed = _at(spec, seed) if data.seed is None else data.seed
    n = data.n
    if split == "held_out":
        if data.held_out == 0:
            raise ValueError("data.held_out is 0: set it (e.g. 2000) to collect held-out data")
        n = data.held_out
        data_seed = data_seed + 1 if data.held_out_seed is None else data.held_out_seed
    own = env is None
    env = make_env(spec) if own else env
    try:
        return collect(env, n, sampler=data.sampler, seed=data_seed, progress_bar=progress_bar)
    finally:
        if own:
            env.close()


def _features(states: Any, base: str) -> np.ndarray:
    from ccmbrl.evaluation.protocols import state_features

    return state_features(np.asarray(states, dtype=np.float64), base).astype(np.float32)


def model_dataset(spec: ExperimentSpec, dataset: Any, env: gym.Env) -> Any:
    """The transitions as the spec's model observes them (``model.observation``).

    :param spec: the spec
    :param dataset: the collected (pixel) dataset, with true states
    :param env: the env
    :return: ``dataset`` itself for pixels, else the same transitions with state observations
    """
    import torch

    from ccmbrl.data import TransitionDataset
    from ccmbrl.envs import base_env_id
    from ccmbrl.planning import StateOracle

    if spec.model.observation == "pixels":
        return dataset
    if spec.model.observation == "state":
        return StateOracle(env=env).state_dataset(dataset)
    base = base_env_id(env)
    obs, nxt = _features(dataset.state, base), _features(dataset.next_state, base)
    return TransitionDataset.from_tensors(
        obs=torch.as_tensor(obs),
        next_obs=torch.as_tensor(nxt),
        action=dataset.action, reward=dataset.reward, terminated=dataset.terminated,
        observation_space=gym.spaces.Box(-np.inf, np.inf, (obs.shape[-1],), np.float32),
        action_space=dataset.action_space,
        meta={**dict(getattr(dataset, "meta", None) or {}), "observation": "state"},
    )  # fmt: skip


def _state_space(spec: ExperimentSpec, env: gym.Env) -> gym.spaces.Box:
    """The flat observation space of a state model (``model.observation`` state / features)."""
    from ccmbrl.envs import base_env_id, get_state_sampler
    from ccmbrl.planning import StateOracle

    if spec.model.observation == "state":
        d = StateOracle(env=env).latent_dim
    else:
        base = base_env_id(env)
        d = _features(get_state_sampler(base)(np.random.default_rng(0), 1), base).shape[-1]
    return gym.spaces.Box(-np.inf, np.inf, (d,), np.float32)


def build_model(spec: ExperimentSpec, env: gym.Env, *, seed: int | None = None) -> Any:
    """The spec's world model, initialised after ``torch.manual_seed(seed)``.

    Pixel models are built by ``for_env`` (the env task's ``task_defaults`` under
    ``model.kwargs``), state models by ``for_spaces`` on the state space, with the same
    defaults. ``"oracle"`` is the ``StateOracle`` of the env; ``"random"`` has no model.

    :param spec: the spec
    :param env: the env
    :param seed: the run's seed (default: the spec's one seed)
    :return: the model, or ``None`` for ``"random"``
    """
    import torch

    from ccmbrl.envs import base_env_id
    from ccmbrl.models import model_class
    from ccmbrl.planning import StateOracle
    from ccmbrl.tasks import TASKS

    if spec.model.name == RANDOM:
        return None
    if spec.model.name == ORACLE:
        return StateOracle(env=env)
    torch.manual_seed(_at(spec, seed))
    cls = model_class(spec.model.name)
    if spec.model.observation == "pixels":
        return cls.for_env(env, **spec.model.kwargs)
    from ccmbrl.envs import get_state_sampler

    base = base_env_id(env)
    defaults = cls.task_defaults(TASKS.get(base))
    space = _state_space(spec, env)
    state_dim = np.shape(get_state_sampler(base)(np.random.default_rng(0), 1))[-1]
    if spec.model.observation == "features" and space.shape[0] != state_dim:
        # the task's known reward and termination read the state's own layout (the cart-pole's
        # θ at index 2), not the features' (cos θ, sin θ there): learn them instead
        defaults.pop("known_reward", None)
    return cls.for_spaces(space, env.action_space, **{**defaults, **spec.model.kwargs})


def _plugins(spec: ExperimentSpec) -> list[Any]:
    from ccmbrl.losses import ControllabilityLoss

    c = spec.controllability
    return (
        [] if c is None else [ControllabilityLoss(beta=c.beta, criterion=c.criterion, **c.kwargs)]
    )


def _trainable(model: Any) -> bool:
    from ccmbrl.planning import StateOracle

    return model is not None and not isinstance(model, StateOracle)


def train(
    spec: ExperimentSpec,
    model: Any,
    dataset: Any,
    *,
    seed: int | None = None,
    **fit_kwargs: Any,
) -> list[dict[str, float]]:
    """Train with the model's recipe (:func:`ccmbrl.recipes.train_model`), the spec's recipe
    overrides and regulariser; the oracle and random rows have nothing to train.

    :param spec: the spec
    :param model: the model from :func:`build_model`
    :param dataset: its dataset (:func:`model_dataset`)
    :param seed: the run's seed (default: the spec's one seed)
    :param fit_kwargs: further ``train_model`` arguments (``progress_bar``, ``tensorboard_log``,
        ``callback``, ``init_from``, ``logger``, …)
    :return: the training history
    """
    from ccmbrl.recipes import train_model

    if not _trainable(model):
        return []
    m = spec.model
    return train_model(model, dataset, plugins=_plugins(spec), epochs=m.epochs,
                       batch_size=m.batch_size, lr=m.lr, dynamics_epochs=m.dynamics_epochs,
                       seed=_at(spec, seed), **fit_kwargs)  # fmt: skip


def trained_model(
    spec: ExperimentSpec,
    env: gym.Env,
    *,
    seed: int | None = None,
    progress_bar: bool = False,
) -> tuple[Any, Any, dict[str, float]]:
    """Collect the spec's training data, build its model and train it (in eval mode after):
    :func:`run`'s steps before scoring, for scripts that score it their own way.

    :param spec: the spec of a learned model (not ``"oracle"`` or ``"random"``)
    :param env: the env (:func:`make_env`)
    :param seed: the run's seed (default: the spec's one seed)
    :param progress_bar: show progress bars
    :return: ``(model, dataset, {"collect_s", "train_s"})``, the dataset as the model observes
        it (:func:`model_dataset`)
    """
    if not _trainable_name(spec.model.name):
        raise ValueError(f"model {spec.model.name!r} is not learned: build it with build_model")
    t = time.perf_counter()  # data first, then the seeded initialisation, as every entry point
    ds = make_dataset(spec, env, seed=seed, progress_bar=progress_bar)
    collect_s = time.perf_counter() - t
    model = build_model(spec, env, seed=seed)
    t = time.perf_counter()
    data = model_dataset(spec, ds, env)
    train(spec, model, data, seed=seed, progress_bar=progress_bar)
    model.eval()
    return model, data, {"collect_s": collect_s, "train_s": time.perf_counter() - t}


def _trainable_name(name: str) -> bool:
    return name not in (ORACLE, RANDOM)


def fit_terminal_value(
    spec: ExperimentSpec,
    model: Any,
    dataset: Any,
    *,
    seed: int | None = None,
    progress_bar: bool = False,
) -> tuple[Any, dict[str, float]]:
    """Fit the spec's terminal value (``spec.value``) for a trained model on its dataset.

    :param spec: the spec (``value`` must be set)
    :param model: the trained model
    :param dataset: its dataset (:func:`model_dataset`)
    :param seed: the run's seed (default: the spec's one seed)
    :param progress_bar: a bar over the fit's steps
    :return: :func:`ccmbrl.planning.fit_value`'s ``(value, info)``
    """
    from ccmbrl.planning import fit_value

    v = spec.value
    if v is None:
        raise ValueError("spec.value is None: set value={} (or value.discount=0.99) to fit one")
    if not _trainable(model):
        raise ValueError(f"model {spec.model.name!r} is not learned: only a learned model's "
                         "latents get a terminal value")  # fmt: skip
    return fit_value(model, dataset, discount=v.discount, steps=v.steps, seed=_at(spec, seed),
                     progress_bar=progress_bar, **v.kwargs)  # fmt: skip


def refit_dynamics(
    spec: ExperimentSpec,
    model: Any,
    dataset: Any,
    *,
    seed: int | None = None,
    progress_bar: bool = False,
    **fit_kwargs: Any,
) -> list[dict[str, float]]:
    """Refit only the latent dynamics of a trained decoupled model (its recipe's ``"dynamics"``
    stage, on the frozen encoder's codes) with the spec's regulariser: how β is applied to
    FrameAE (the demo's β > 0 row, the sweep's ``refit`` cells).

    :param spec: the spec (``model.dynamics_epochs``: the refit's epochs, default the recipe's)
    :param model: the trained model
    :param dataset: its dataset
    :param seed: the run's seed (default: the spec's one seed)
    :param progress_bar: show a progress bar
    :param fit_kwargs: further ``fit`` arguments (``tensorboard_log``, ``logger``, …)
    :return: the refit's history
    """
    from ccmbrl.recipes import run_stage

    stage = next((s for s in model.recipe_stages() if s.name == "dynamics"), None)
    if stage is None:
        names = [s.name for s in model.recipe_stages()]
        raise ValueError(
            f"{type(model).__name__}'s recipe has stages {names}, no 'dynamics' stage to refit: "
            "use a decoupled model (e.g. FrameAE), or train() the whole model"
        )
    epochs = stage.epochs if spec.model.dynamics_epochs is None else spec.model.dynamics_epochs
    # fit_kwargs=True: the refit gets its own TensorBoard run / logger
    stage = dataclasses.replace(stage, epochs=epochs, fit_kwargs=True)
    return run_stage(model, stage, dataset, plugins=_plugins(spec), seed=_at(spec, seed),
                     progress_bar=progress_bar, **fit_kwargs)  # fmt: skip


def _protocol_name(env: gym.Env) -> str:
    """The protocol an env is scored on when a spec leaves it out (``protocol.name=None``): the
    one its record names (:func:`ccmbrl.evaluation.default_protocol`), or ``"episodes"``
    (Gymnasium's own starts) for an env whose record names none."""
    from ccmbrl.envs import ENV_RECORDS, base_env_id
    from ccmbrl.evaluation import default_protocol

    record = ENV_RECORDS.get(base_env_id(env, default=None) or "")
    if record is None or record.protocol is None:
        return EPISODES
    return default_protocol(env).name


def resolve_protocol(spec: ExperimentSpec, env: gym.Env) -> Any:
    """The spec's protocol, checked against the env; ``None`` for ``"episodes"``.

    :param spec: the spec
    :param env: the env
    :return: a :class:`ccmbrl.evaluation.Protocol` or ``None``
    """
    from ccmbrl.evaluation import check_protocol

    name = spec.protocol.name or _protocol_name(env)
    if name == EPISODES:
        return None
    try:
        return check_protocol(name, env)
    except ValueError as err:
        raise ValueError(f"protocol.name: {err} (or null for the env's own)") from None


def build_planner(spec: ExperimentSpec, env: gym.Env, *, seed: int | None = None) -> Any:
    """The spec's planner at ``resolve_horizon(env, planner.horizon)``.

    :param spec: the spec
    :param env: the env (its task and time step give the default horizon)
    :param seed: the run's seed (default: the spec's one seed; ``planner.seed`` wins)
    :return: the planner
    """
    from ccmbrl.planning import make_planner, resolve_horizon

    p = spec.planner
    planner_seed = _at(spec, seed) if p.seed is None else p.seed
    horizon = resolve_horizon(env, p.horizon)
    return make_planner(p.name, horizon=horizon, seed=planner_seed, **p.kwargs)


def latent_fn(spec: ExperimentSpec, env: gym.Env) -> Any:
    """The ``(obs, info) -> latent`` a state model plans from; ``None`` for a pixel model (its
    encoder).

    :param spec: the spec
    :param env: the env
    :return: the latent function or ``None``
    """
    import torch

    from ccmbrl import evaluation as ev
    from ccmbrl.envs import base_env_id
    from ccmbrl.planning import StateOracle

    if spec.model.name == ORACLE or spec.model.observation == "state":
        return ev.oracle_latent_fn(StateOracle(env=env))
    if spec.model.observation == "pixels":
        return None
    base = base_env_id(env)

    def features(obs: Any, info: dict) -> torch.Tensor:
        return torch.as_tensor(_features(np.asarray(info["state"])[None], base))

    return features


def make_controller(
    spec: ExperimentSpec,
    model: Any,
    env: gym.Env,
    *,
    seed: int | None = None,
    terminal_value: Any = None,
) -> Any:
    """The closed-loop controller of a row: MPC with the spec's planner on its objective.

    The oracle is built by :func:`ccmbrl.evaluation.oracle_controller`, learned models by
    :func:`ccmbrl.evaluation.mpc_controller` (``"return"``: ``RewardObjective(model)``;
    ``"quadratic"``: the protocol's latent goal cost); under ``"episodes"`` a model plans on its
    predicted return. ``"random"`` is a :class:`~ccmbrl.evaluation.RandomController`.

    :param spec: the spec
    :param model: the trained model (``None`` for ``"random"``, or the oracle built afresh)
    :param env: the env
    :param seed: the run's seed (default: the spec's one seed)
    :param terminal_value: a learned model's value of the latent after the horizon
        (:func:`fit_terminal_value`), added to the ``"return"`` objective; ``None``: none
    :return: a controller (``reset(seed)``, ``act(obs, info)``)
    """
    from ccmbrl import evaluation as ev
    from ccmbrl.planning import RewardObjective, StateOracle

    if spec.model.name == RANDOM:
        return ev.RandomController(env.action_space, seed=_at(spec, seed))
    protocol = resolve_protocol(spec, env)
    planner = build_planner(spec, env, seed=seed)
    objective = spec.protocol.objective
    oracle = spec.model.name == ORACLE
    if oracle and protocol is not None:
        return ev.oracle_controller(env, protocol, planner, objective=objective, oracle=model)
    if oracle and model is None:
        model = StateOracle(env=env)
    if model is None:
        raise ValueError(f"model {spec.model.name!r} needs a trained model: build_model + train")
    if terminal_value is not None and (objective != "return" or oracle):
        raise ValueError(
            f"a terminal value needs a learned model on the 'return' objective, not model "
            f"{spec.model.name!r} on {objective!r}: set protocol.objective=return, or drop it"
        )
    cost = RewardObjective(model, terminal_value=terminal_value) if objective == "return" else None
    if protocol is None:
        if cost is None:
            raise ValueError(
                "protocol 'episodes' has no goal for the quadratic cost: set protocol.objective "
                "to 'return', or name a protocol of the env"
            )
        return ev.LatentMPC(model, planner, cost, env.action_space, latent_fn=latent_fn(spec, env))
    return ev.mpc_controller(model, env, planner, protocol, latent_fn=latent_fn(spec, env),
                             cost=cost)  # fmt: skip


def evaluate(
    spec: ExperimentSpec,
    controller: Any,
    env: gym.Env,
    *,
    seed: int | None = None,
    progress_bar: bool = False,
) -> dict[str, Any]:
    """Score a controller under the spec's protocol (``protocol.seed``, else the run's seed).

    :param spec: the spec
    :param controller: a controller (:func:`make_controller` or your own)
    :param env: the env
    :param seed: the run's seed (default: the spec's one seed)
    :param progress_bar: a bar over start states
    :return: :func:`ccmbrl.evaluation.evaluate_controller`'s dict, or
        :func:`ccmbrl.evaluation.episode_returns`'
    """
    from ccmbrl import evaluation as ev

    p = spec.protocol
    start_seed = _at(spec, seed) if p.seed is None else p.seed
    protocol = resolve_protocol(spec, env)
    if protocol is None:
        return ev.episode_returns(controller, env, p.n_starts or DEFAULT_EPISODES, start_seed,
                               p.steps)  # fmt: skip
    return ev.evaluate_controller(controller, env, protocol, n_starts=p.n_starts, steps=p.steps,
                                  state_Q=p.state_Q, state_R=p.state_R, seed=start_seed,
                                  progress_bar=progress_bar)  # fmt: skip


def score(
    spec: ExperimentSpec,
    model: Any,
    env: gym.Env,
    *,
    seed: int | None = None,
    progress_bar: bool = False,
    terminal_value: Any = None,
) -> dict[str, Any]:
    """:func:`evaluate` of :func:`make_controller`, with ``ms_per_action`` and ``horizon``.

    :param spec: the spec
    :param model: the trained model (``None`` for ``"random"`` / a fresh oracle)
    :param env: the env
    :param seed: the run's seed (default: the spec's one seed)
    :param progress_bar: a bar over start states
    :param terminal_value: the model's terminal value (:func:`fit_terminal_value`), or ``None``
    :return: the scores (see :class:`ExperimentResult`)
    """
    from ccmbrl.planning import resolve_horizon

    t = time.perf_counter()
    controller = make_controller(spec, model, env, seed=seed, terminal_value=terminal_value)
    res = evaluate(spec, controller, env, seed=seed, progress_bar=progress_bar)
    elapsed = time.perf_counter() - t
    protocol = resolve_protocol(spec, env)
    if protocol is None:
        actions = max(sum(res["lengths"]), 1)
    else:  # the planned actions of full-length episodes
        actions = len(res["time_in_goal_per_start"]) * (spec.protocol.steps or protocol.steps)
    res["ms_per_action"] = 1000 * elapsed / actions
    res["horizon"] = resolve_horizon(env, spec.planner.horizon)
    res["protocol"] = EPISODES if protocol is None else protocol.name
    return res


def probe(model: Any, held_out: Any) -> dict[str, dict[str, float]]:
    """Held-out probe R² of a model's latent per state feature (:func:`ccmbrl.evaluation.probe_r2`).

    :param model: a trained model with an encoder
    :param held_out: held-out transitions (:func:`make_dataset` ``split="held_out"``)
    :return: ``{"quadratic": {...}, "linear": {...}}`` keyed by feature name
    """
    from ccmbrl import evaluation as ev

    def named(r2: dict[str, float]) -> dict[str, float]:
        return {k.removeprefix("probe/r2_"): v for k, v in r2.items()}

    return {"quadratic": named(ev.probe_r2(model, held_out)),
            "linear": named(ev.probe_r2(model, held_out, quadratic=False))}  # fmt: skip


def run(spec: ExperimentSpec, *, progress_bar: bool = False) -> ExperimentResult:
    """Run the experiment: for every seed, collect, build, train and score (the module's steps).

    :param spec: the spec (or its dict)
    :param progress_bar: show progress bars
    :return: the result, one row per seed
    """
    if isinstance(spec, Mapping):
        spec = ExperimentSpec.from_dict(spec, "spec")
    rows = []
    for seed in spec.seeds:
        env = make_env(spec)
        try:
            row: dict[str, Any] = {"seed": seed, "collect_s": 0.0, "train_s": 0.0}
            learned = _trainable_name(spec.model.name)
            value = None
            if not learned:
                model = build_model(spec, env, seed=seed)
            else:
                model, data, times = trained_model(spec, env, seed=seed, progress_bar=progress_bar)
                row.update(times)
                if spec.value is not None:
                    t = time.perf_counter()
                    value, info = fit_terminal_value(spec, model, data, seed=seed,
                                                     progress_bar=progress_bar)  # fmt: skip
                    row.update({f"value_{k}": x for k, x in info.items()},
                               value_s=time.perf_counter() - t)  # fmt: skip
            row.update(score(spec, model, env, seed=seed, progress_bar=progress_bar,
                             terminal_value=value))  # fmt: skip
            if spec.probe and learned:
                r2 = probe(model, make_dataset(spec, env, split="held_out", seed=seed))
                row["probe_r2"], row["probe_r2_linear"] = r2["quadratic"], r2["linear"]
        finally:
            env.close()
        rows.append(row)
    return ExperimentResult(spec, rows)


# -- the lab notebook's command line -------------------------------------------------------------
def spec_parser(default: ExperimentSpec, description: str | None = None) -> argparse.ArgumentParser:
    """An argument parser for a script around a spec: ``SECTION.FIELD=VALUE`` settings over
    ``default`` (or over ``--spec FILE``), and ``--variant`` for rows that differ in a few
    settings (each a JSON object of settings). Add the script's own arguments to it.

    :param default: the script's spec
    :param description: the script's description
    :return: the parser (read it with :func:`spec_from_argv` / :func:`variants_from_args`)
    """
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("settings", nargs="*", metavar="SECTION.FIELD=VALUE",
                        help="spec settings, values as JSON: model.epochs=10 "
                             "'model.kwargs={\"blur\": 0}' seeds=[0,1]")  # fmt: skip
    parser.add_argument("--spec", help="a spec JSON file to start from instead of the script's")
    parser.add_argument("--variant", action="append", default=[], metavar="JSON",
                        help='one row\'s settings over the spec, e.g. \'{"planner.horizon": 30}\' '
                             "(repeatable; default: the spec itself)")  # fmt: skip
    parser.add_argument("--print-spec", action="store_true", help="print the spec and exit")
    parser.set_defaults(_default_spec=default)
    return parser


def _spec_from_args(args: argparse.Namespace) -> ExperimentSpec:
    base = ExperimentSpec.load(args.spec) if args.spec else args._default_spec
    spec = base.override(*args.settings)
    if args.print_spec:
        print(json.dumps(spec.to_dict(), indent=1))
        raise SystemExit(0)
    return spec


def variants_from_args(args: argparse.Namespace, spec: ExperimentSpec) -> list[ExperimentSpec]:
    """The ``--variant`` specs over ``spec`` (``[spec]`` without any).

    :param args: :func:`spec_parser`'s parsed arguments
    :param spec: the script's spec (from :func:`spec_from_argv`)
    :return: one spec per variant
    """
    out = []
    for text in args.variant:
        try:
            settings = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"--variant {text!r} is not JSON ({err.msg}): write e.g. "
                             '\'{"planner.horizon": 30}\'') from None  # fmt: skip
        if not isinstance(settings, dict):
            raise ValueError(f"--variant {text!r} must be a JSON object of SECTION.FIELD: VALUE")
        out.append(spec.override(*(f"{k}={json.dumps(v)}" for k, v in settings.items())))
    return out or [spec]


def spec_from_argv(
    default: ExperimentSpec | argparse.ArgumentParser,
    argv: Sequence[str] | None = None,
) -> tuple[ExperimentSpec, argparse.Namespace]:
    """Parse a script's command line into its spec (settings over the default).

    :param default: the script's spec, or a :func:`spec_parser` it extended
    :param argv: the arguments (default ``sys.argv[1:]``)
    :return: the spec and the parsed arguments (for ``--variant`` and the script's own)
    """
    parser = default if isinstance(default, argparse.ArgumentParser) else spec_parser(default)
    args = parser.parse_args(argv)
    try:
        return _spec_from_args(args), args
    except ValueError as err:
        parser.error(str(err))
        raise  # parser.error exits; this keeps type checkers content
