"""A cell, resolved once: :class:`RunConfig` (what was asked, every argument checked when it is made)
and :func:`resolve`, which turns it into a frozen :class:`CellSpec` holding everything resolved.

``resolve`` is the only place that reads ``baselines/<algo>.yml``, applies the protocol and its options,
λ and the cell's overrides to the hyper-parameters, fixes the budget, finds the V^M artifact and
hashes it, names the cell's folder and computes its identity. The runner, sweeps, the ablation study,
the figures and the ledger take a :class:`CellSpec` (or resolve a :class:`RunConfig` once at their
top) and read its fields; ``config.json`` records the spec (:meth:`CellSpec.to_config`) and
:func:`from_config` reads it back.

The folder of a cell (``docs/design.md``, "Cells"): ``<out>/<task folder>/<cell>/seed<k>`` with

* task folder: the task's ``name``; ``<name>-set-<hash8>`` for a ``--set`` variant; ``<name>-<hash8>``
  for a task file whose content differs from the registered task of the same name; for an arena
  family's cell (``n_arenas``) ``<family>-n<N>`` (``<family>-<hash8>-n<N>`` for a family file whose
  content differs from the shipped family of that name);
* cell: ``<algo>-<variant>-lam<λ>`` + the protocol's suffix (``-paper``, ``-o<hash6>`` of the options
  that change the arm) + ``-vm<hash8>`` when the V^M is not the cell's default one (``--vm`` another
  artifact; the hash is the artifact's payload checksum) + ``-batched`` for the batched engine.

The identity is a digest of the resolved task's content hash, the V^M file's sha256, the budget, the
hyper-parameters of ``baselines/<algo>.yml`` with the cell's overrides and the resolved protocol
options that can change the arm, and for an arena family's cell the family's content hash and
``n_arenas``; options added after cells were archived (``protocol.LATER``) and the ``sb3`` engine are
left out at the value earlier runs had, so earlier cells keep their identities.

Arena families (``n_arenas``, docs/design.md D12): ``task`` names a family (``tasks/families/``); the
cell trains on the first ``n_arenas`` accepted arenas of its train split (``MBB/CarArena-v1``), with
the family's base task's hyper-parameters, and its MBB arm's V^M is the per-arena VI grid
(:class:`mbb_suite.value.arenas.ArenaValue`: ``vm_kind = "arena-grid"``, ``vm_path`` the family file,
``vm_sha256`` the family's content hash). Variants ``baseline`` and ``vi-fixed``, PPO only.
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import yaml

from mbb_suite import task as task_lib
from mbb_suite.io.checks import UserError, check_choice, check_int, check_number
from mbb_suite.paths import data_dir
from mbb_suite.rl import protocol as protocol_lib

ENGINES = ("sb3", "batched")
ARENA_VARIANTS = ("baseline", "vi-fixed")   # the variants of an arena family's cell


class MissingArtifact(UserError, FileNotFoundError):
    """A cell's V^M artifact does not exist (a user error, and a missing file)."""


@dataclass
class RunConfig:
    """What a user asked for: one training cell (the ``mbb-suite train`` flags, a sweep entry, a study
    item's arm, a figure's cell). Checked when made; :func:`resolve` turns it into a :class:`CellSpec`."""

    task: str
    task_set: tuple[str, ...] = ()       # key=value overrides of the task file (a task variant)
    algo: str = "ppo"
    variant: str = "baseline"
    lam: float = 1.0
    seed: int = 0
    timesteps: int | None = None         # default: the YAML's n_timesteps
    out: str = "results"
    vm: str | None = None                # V^M artifact; default: see CellSpec.vm_path / docs/design.md
    eval_every: int = 10240
    eval_episodes: int = 5
    checkpoint_every: int = 10240
    snapshot_iterations: tuple[int, ...] = ()   # PPO: also save the policy after these iterations
    replay_every: int = 0                # Rerun: record evaluation episodes every N iterations (0: never)
    replay_episodes: int = 2
    recorder: str = "rerun"              # the training recorder plugin (runner.recorder) that replays use
    gradient_probe: bool = False         # PPO: per-iteration advantage ranges and gradient covariance (fig6)
    ghost_critic: bool | None = None     # PPO MBB variants: also fit a ghost V^pi; None: where it is read
                                         # (replays, snapshots for fig5, the gradient probe of fig6)
    protocol: str = "fair"               # training machinery (mbb_suite.rl.protocol): "fair" or "paper"
    protocol_options: dict = field(default_factory=dict)   # single options flipped on top of the protocol
    overrides: dict = field(default_factory=dict)   # extra hyper-parameters (tests, quick runs)
    engine: str = "sb3"                  # "sb3" (the reference implementation) or "batched" (D11)
    n_arenas: int | None = None          # set: ``task`` is an arena family, trained on its first N train arenas

    def __post_init__(self) -> None:
        self.task_set = tuple(self.task_set)
        self.snapshot_iterations = tuple(self.snapshot_iterations)
        self.validate()

    def validate(self) -> None:
        """Refuse out-of-range settings up front (:class:`UserError` naming the ``mbb-suite train`` flag,
        or the field where there is none)."""
        from mbb_suite.rl.ppo import VARIANTS
        from mbb_suite.rl.td3 import VARIANTS as TD3_VARIANTS

        check_choice("--algo", self.algo, ("ppo", "td3"))
        check_choice("--variant", self.variant, VARIANTS if self.algo == "ppo" else TD3_VARIANTS)
        check_number("--lam", self.lam, 0.0, 1.0)
        check_int("--seed", self.seed, 0, 2**32 - 1)
        check_int("--timesteps", self.timesteps, 1, optional=True)
        check_int("--eval-every", self.eval_every, 1)
        check_int("--eval-episodes", self.eval_episodes, 1)
        check_int("checkpoint_every", self.checkpoint_every, 1)
        check_int("replay_every", self.replay_every, 0)
        check_int("replay_episodes", self.replay_episodes, 1)
        check_choice("--engine", self.engine, ENGINES)
        for k in self.snapshot_iterations:
            check_int("snapshot_iterations", k, 0)
        check_int("--n-arenas", self.n_arenas, 1, optional=True)
        if self.n_arenas is not None:
            if self.algo != "ppo":
                raise UserError(f"--algo {self.algo}: an arena family trains PPO only (an off-policy replay buffer "
                                f"outlives the record of which arena its observations came from)")
            if self.variant not in ARENA_VARIANTS:
                raise UserError(f"--variant {self.variant}: an arena family's V^M is the per-arena VI grid, which is "
                                f"not fine-tuned: expected one of {list(ARENA_VARIANTS)}")
            if self.task_set:
                raise UserError("--set: task overrides do not apply to an arena family (edit the family file)")
            if self.vm:
                raise UserError("--vm: an arena family's V^M is the per-arena VI grid; it takes no artifact")
        protocol_lib.check(self.protocol, self.protocol_options)
        if not isinstance(self.overrides, dict):
            raise UserError(f"overrides must be a dict of hyper-parameters, got {self.overrides!r}")

    @property
    def wants_ghost(self) -> bool:
        """Whether an MBB PPO arm fits the ghost V^pi: ``ghost_critic``, or (None) when something reads it --
        Rerun replays (V^pi along the path), policy snapshots (fig5's baseline advantages), the gradient
        probe. The ghost never changes the policy's steps; it costs ~25 % of an MBB cell's time."""
        if self.ghost_critic is not None:
            return bool(self.ghost_critic) or self.gradient_probe
        return bool(self.replay_every or self.snapshot_iterations or self.gradient_probe)

    @property
    def label(self) -> str:
        """``<out>/<task>[set]/<algo>-<variant>-lam<λ>/seed<k>`` without resolving anything (for reports
        of cells that may not resolve, e.g. a broken task file)."""
        variant = f"[{' '.join(self.task_set)}]" if self.task_set else ""
        if self.n_arenas is not None:
            variant += f"-n{self.n_arenas}"
        lam = f"lam{self.lam:g}" if self.algo == "ppo" else "lam-"
        return f"{self.out}/{Path(self.task).stem}{variant}/{self.algo}-{self.variant}-{lam}/seed{self.seed}"

    def resolve(self) -> "CellSpec":
        return resolve(self)

    def run_dir(self) -> Path:
        """The cell's folder (:attr:`CellSpec.run_dir`; resolves the cell)."""
        return resolve(self).run_dir


@dataclass(frozen=True)
class CellSpec:
    """Everything a cell's training reads, resolved once by :func:`resolve`. Never mutated; consumers
    read fields and never resolve again."""

    run: RunConfig               # the request as asked (a copy)
    task: task_lib.Task = field(compare=False)   # with its overrides; ``task.source`` is the resolved TOML
    task_hash: str               # its content hash (specs compare by it: a Task holds arrays)
    env_id: str                  # the registered id whose hyper-parameters the cell takes
    protocol: str
    options: dict                # every protocol option, resolved for the task
    source_hyperparameters: dict   # baselines/<algo>.yml for env_id with the cell's overrides (the identity's)
    hyperparameters: dict        # the values training uses: the protocol, its options and λ applied
    total_timesteps: int
    vm_path: "str | None"        # None for a baseline
    vm_sha256: "str | None"      # the artifact file's sha256 (identity, resume check)
    vm_payload: "str | None"     # the artifact's payload checksum (the folder's -vm tag)
    vm_kind: "str | None"        # "network" (.pt) or "grid" (.npz)
    vm_found_by: "str | None"    # "--vm", "reference" (the protocol's recovered V^M) or "default"
    vm_discount_override: bool   # load it with its own per-backup discount (the reference's artifacts)
    engine: str
    task_folder: str
    cell: str                    # the cell folder's name (every seed of the arm)
    run_dir: Path
    identity: str
    # where this process reads the V^M when it cannot read ``vm_path`` (a Ray node without the driver's
    # disk: a copy of the same bytes, sha256 checked); never recorded, never compared
    vm_file: "str | None" = field(default=None, compare=False)
    # an arena family's cell: the family (its ``hash`` is compared through ``identity``) and its train arenas
    family: "families.Family | None" = field(default=None, compare=False)
    n_arenas: "int | None" = None

    @property
    def algo(self) -> str:
        return self.run.algo

    @property
    def variant(self) -> str:
        return self.run.variant

    @property
    def lam(self) -> float:
        return self.run.lam

    @property
    def seed(self) -> int:
        return self.run.seed

    @property
    def wants_ghost(self) -> bool:
        return self.run.wants_ghost

    @property
    def gamma(self) -> float:
        return float(self.hyperparameters["gamma"])

    @property
    def name(self) -> str:
        """``<task> <cell> seed<k>`` (progress lines)."""
        return f"{self.task.name} {self.cell} seed{self.seed}"

    def to_config(self) -> dict:
        """What ``config.json`` records of the spec (the runner adds ``versions``)."""
        run = asdict(self.run)
        if run["n_arenas"] is None:   # added with arena families: a task's cell records what it did before
            del run["n_arenas"]
        return {"run": run, "engine": self.engine, "identity": self.identity,
                "total_timesteps": self.total_timesteps, "task_file": str(self.task.path),
                "task_hash": self.task.hash, "task_overrides": list(self.task.overrides),
                "task_toml": self.task.source, "env_id": self.env_id,
                "hyperparameters": self.hyperparameters, "source_hyperparameters": self.source_hyperparameters,
                "protocol": {"name": self.protocol, "options": self.run.protocol_options, "resolved": self.options},
                "vm": ({"path": self.vm_path, "sha256": self.vm_sha256, "payload_sha256": self.vm_payload,
                        "kind": self.vm_kind, "found_by": self.vm_found_by,
                        "discount_override": self.vm_discount_override} if self.vm_path else None),
                "folder": {"task": self.task_folder, "cell": self.cell},
                **({"arenas": self.arenas_record} if self.family is not None else {})}

    @property
    def arenas_record(self) -> "dict | None":
        """What an arena family's cell trains on (``config.json``'s ``arenas``; None for a task's cell)."""
        if self.family is None:
            return None
        return {"family": self.family.name, "family_file": str(self.family.path), "family_hash": self.family.hash,
                "split": "train", "n_arenas": self.n_arenas}


# --- the resolver -----------------------------------------------------------------------------------

def resolve(cfg: RunConfig) -> CellSpec:
    """The :class:`CellSpec` of ``cfg``: the one place a cell is resolved (see the module docstring)."""
    cfg.validate()
    run = copy.deepcopy(cfg)
    family = _family(run) if run.n_arenas is not None else None
    task = family.base_task if family is not None else task_lib.load(run.task, run.task_set)
    env_id = _env_id(task)
    options = protocol_lib.resolve(run.protocol, run.protocol_options, task)
    if family is not None:
        options["vm_source"] = "suite"   # the per-arena grid: no reference V^M was recovered for an arena
    source = {**_yaml_hyperparameters(run.algo, env_id), **run.overrides}
    total = int(run.timesteps or source["n_timesteps"])
    applied = _applied(run, env_id, options, total)
    vm_sha = vm_payload = vm_kind = None
    override = False
    if family is not None:
        vm_path, found_by = (str(family.path), "family") if run.variant != "baseline" else (None, None)
        if vm_path is not None:
            vm_sha = vm_payload = family.hash
            vm_kind = "arena-grid"
    else:
        vm_path, found_by = _vm_path(run, task, options, float(applied["gamma"]))
    if vm_path is not None and family is None:
        if not Path(vm_path).is_file():
            raise MissingArtifact(f"--vm: V^M artifact {vm_path} not found ({found_by}); build it with `mbb-suite fit` "
                            f"or pass --vm PATH")
        vm_sha, vm_payload = _sha256(vm_path), _payload(vm_path)
        vm_kind = "grid" if Path(vm_path).suffix == ".npz" else "network"
        override = found_by in ("--vm", "reference") and bool(_metadata(vm_path).get("discount_override"))
    folder = task_folder(task) if family is None else family_folder(family, run.n_arenas)
    cell = _cell_name(run, vm_payload, task, options, float(applied["gamma"]))
    arenas = None if family is None else {"family_hash": family.hash, "n_arenas": run.n_arenas}
    identity = identity_digest(task.hash, vm_sha, total, source, options, run.algo, run.variant, run.engine, arenas)
    return CellSpec(run=run, task=task, task_hash=task.hash, env_id=env_id, protocol=run.protocol, options=options,
                    source_hyperparameters=source, hyperparameters=applied, total_timesteps=total,
                    vm_path=vm_path, vm_sha256=vm_sha, vm_payload=vm_payload, vm_kind=vm_kind,
                    vm_found_by=found_by, vm_discount_override=override, engine=run.engine,
                    task_folder=folder, cell=cell, run_dir=Path(run.out) / folder / cell / f"seed{run.seed}",
                    identity=identity, family=family, n_arenas=run.n_arenas)


def _family(run: RunConfig):
    """The arena family ``run.task`` names (:class:`UserError` naming ``--task`` when it is none)."""
    from mbb_suite.task import families

    try:
        return families.load_family(run.task)
    except task_lib.TaskError as exc:
        raise UserError(f"--task {run.task!r} with --n-arenas: {exc}") from None


def family_folder(family, n_arenas: int) -> str:
    """An arena family's cell folder: ``<family>-n<N>``; ``<family>-<hash8>-n<N>`` for a family file whose
    content differs from the shipped family of that name (or that ships none)."""
    from mbb_suite.task import families

    shipped = family.name in families.available_families() and families.load_family(family.name).hash == family.hash
    return f"{family.name}-n{n_arenas}" if shipped else f"{family.name}-{family.hash[:8]}-n{n_arenas}"


def from_config(config: dict, out: "str | None" = None) -> CellSpec:
    """The spec a ``config.json`` recorded, resolved again from its ``run`` (with ``out`` in place of the
    recorded results folder when given); raises :class:`UserError` when the resolution now differs
    from the record (the task, the V^M or the code changed since)."""
    names = {f.name for f in fields(RunConfig)}
    run = RunConfig(**{k: (tuple(v) if isinstance(v, list) else v)
                       for k, v in config["run"].items() if k in names})
    if out is not None:
        run.out = str(out)
    spec = resolve(run)
    recorded = config.get("identity") or recorded_identity_of(config)
    if recorded != spec.identity:
        raise UserError(f"config.json records identity {recorded}, the same request resolves to {spec.identity} now "
                        f"(task_hash {config.get('task_hash')} -> {spec.task.hash}, V^M "
                        f"{(config.get('vm') or {}).get('sha256')} -> {spec.vm_sha256})")
    return spec


def task_folder(task: task_lib.Task) -> str:
    """A task's results folder: its name; ``<name>-set-<hash8>`` for a ``--set`` variant; ``<name>-<hash8>``
    for a task whose content differs from the registered task of the same name (a file that
    ``extends`` it without a ``name`` of its own)."""
    if task.overrides:
        return f"{task.name}-set-{task.hash[:8]}"
    if task.name in task_lib.available() and _registered_hash(task.name) != task.hash:
        return f"{task.name}-{task.hash[:8]}"
    return task.name


def _registered_hash(name: str) -> str:
    return task_lib.load(name).hash


def _cell_name(run: RunConfig, vm_payload, task, options, gamma) -> str:
    lam = f"lam{run.lam:g}" if run.algo == "ppo" else "lam-"
    name = f"{run.algo}-{run.variant}-{lam}{protocol_lib.suffix(run.protocol, run.protocol_options, run.algo, run.variant)}"
    if run.vm and run.variant != "baseline" and vm_payload != _default_payload(run, task, options, gamma):
        name += f"-vm{vm_payload[:8]}"
    if run.engine != "sb3":
        name += f"-{run.engine}"
    return name


def _default_payload(run: RunConfig, task, options, gamma) -> "str | None":
    """The payload checksum of the V^M the cell would read without ``--vm`` (None if there is none)."""
    try:
        path, _ = _vm_path(RunConfig(**{**asdict(run), "vm": None}), task, options, gamma)
        return _payload(path) if path and Path(path).is_file() else None
    except (OSError, ValueError):
        return None


def identity_digest(task_hash: str, vm_sha256: "str | None", total: int, hyper: dict, resolved: dict,
                    algo: str, variant: str, engine: str = "sb3", arenas: "dict | None" = None) -> str:
    """The identity of a cell from the fields ``config.json`` records (see the module docstring);
    ``arenas``: an arena family's cell's ``{"family_hash", "n_arenas"}``."""
    fields_ = {"task_hash": task_hash, "vm_sha256": vm_sha256 or "", "total_timesteps": int(total),
               "hyperparameters": hyper,
               "protocol": protocol_lib.identity_options(resolved, algo, variant)}
    if engine != "sb3":   # the engine added after SB3 cells were archived: theirs stay as they were
        fields_["engine"] = engine
    if arenas is not None:
        fields_["arenas"] = {"family_hash": arenas["family_hash"], "n_arenas": int(arenas["n_arenas"])}
    text = json.dumps(json.loads(json.dumps(fields_, default=str)), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def recorded_identity_of(config: dict) -> str:
    """The identity computed from a ``config.json``'s fields (a config written before the spec recorded
    ``source_hyperparameters`` recorded them as ``hyperparameters``)."""
    run = config.get("run", {})
    return identity_digest(config.get("task_hash", ""), (config.get("vm") or {}).get("sha256"),
                           config.get("total_timesteps", 0),
                           config.get("source_hyperparameters", config.get("hyperparameters", {})),
                           (config.get("protocol") or {}).get("resolved", {}), run.get("algo", "ppo"),
                           run.get("variant", "baseline"), config.get("engine", run.get("engine", "sb3")),
                           config.get("arenas"))


def recorded_identity(run_dir: "str | Path") -> "str | None":
    """The identity of the run in ``run_dir``, from its ``config.json`` (None without one)."""
    try:
        config = json.loads((Path(run_dir) / "config.json").read_text())
    except (OSError, ValueError):
        return None
    return recorded_identity_of(config)


def _yaml_hyperparameters(algo: str, env_id: str) -> dict:
    """The rl-zoo-style hyper-parameters of ``baselines/<algo>.yml`` for ``env_id`` (the file parsed once per
    content stamp: :func:`mbb_suite.io.stamped.parsed`)."""
    from mbb_suite.io.stamped import parsed

    path = data_dir("baselines") / f"{algo}.yml"
    table = parsed(path, _parse_yaml)
    if env_id not in table:
        raise ValueError(f"{path}: no entry for {env_id!r} (have {sorted(table)})")
    return dict(table[env_id])


def _parse_yaml(path: Path) -> dict:
    return yaml.safe_load(path.read_text())


def _applied(run: RunConfig, env_id: str, options: dict, total: int) -> dict:
    """The hyper-parameters training uses: the YAML's, the protocol's ``vf_coef`` (PPO) / ``td3_lr`` (TD3)
    on top, then the cell's overrides, then λ (PPO's ``gae_lambda`` is the cell's λ whatever the file
    says) and the budget."""
    hyper = _yaml_hyperparameters(run.algo, env_id)
    if run.algo == "ppo":
        hyper["vf_coef"] = options["vf_coef"]
    else:
        hyper["learning_rate"] = options["td3_lr"]
    hyper.update(run.overrides)
    if run.algo == "ppo":
        hyper["gae_lambda"] = float(run.lam)
    hyper["n_timesteps"] = int(total)
    for key, value in hyper.items():   # YAML's !!float 3e5 and friends as plain numbers
        if isinstance(value, float) and value.is_integer() and key in ("n_timesteps", "buffer_size", "learning_starts"):
            hyper[key] = int(value)
    return hyper


def _env_id(task: task_lib.Task) -> str:
    """The registered id of the task (its hyper-parameters in ``baselines/<algo>.yml``); a custom task
    takes its robot's v1 id."""
    from mbb_suite import envs

    ids = {"car": envs.ENV_IDS["car"], "quadrotor": envs.ENV_IDS["quadrotor"]}
    return envs.ENV_IDS.get(task.name, ids[task.robot.name])


def _vm_path(run: RunConfig, task, options: dict, gamma: float) -> "tuple[str | None, str | None]":
    """The V^M artifact of a cell and how it was found: ``--vm``; else, where the protocol's ``vm_source``
    is ``reference*`` and a V^M of the reference was recovered for the task and source
    (:func:`mbb_suite.rl.protocol.reference_vm`: the car's VI network), that one; else the suite's
    artifact for the task's value hash and the cell's gamma (:func:`mbb_suite.value.default_artifact`:
    the user data folder first, then ``baselines/``). ``(None, None)`` for a baseline."""
    from mbb_suite import value

    if run.variant == "baseline":
        return None, None
    if run.vm:
        return str(run.vm), "--vm"
    if options["vm_source"].startswith("reference"):
        path = protocol_lib.reference_vm(task, run.variant, run.algo, options["vm_source"])
        if path is not None:
            return str(data_dir("baselines") / path), "reference"
    return str(value.default_artifact(task, run.variant.split("-")[0], gamma)), "default"


_FILE_CACHE: dict = {}


def _cached(kind: str, path, compute):
    """``compute(path)`` memoised by the file's path, size and modification time."""
    path = Path(path)
    stat = path.stat()
    key = (kind, str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    if key not in _FILE_CACHE:
        _FILE_CACHE[key] = compute(path)
    return _FILE_CACHE[key]


def _sha256(path) -> str:
    return _cached("sha256", path, lambda p: hashlib.sha256(p.read_bytes()).hexdigest())


def _metadata(path) -> dict:
    from mbb_suite import value

    return _cached("metadata", path, value.read_metadata)


def _payload(path) -> str:
    """The artifact's recorded payload checksum (its file's sha256 where it records none)."""
    return _metadata(path).get("payload_sha256") or _sha256(path)

