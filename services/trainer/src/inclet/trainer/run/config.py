"""The run configuration: what to train and how.

The defaults make CLEVR-Robot learn at the paper's pace with rollouts a 2-core machine collects quickly; where
they differ from the paper's Table 2, `bench/ppo_study.md` says why. `preset="paper"` gives the paper's method
and Table 2's values.
"""

from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, Tag, model_validator

from inclet.client import EncodeOptions
from inclet.envs import ENV_OF_ID
from inclet.envs.declaration import EnvDeclaration, builtin, resolve
from inclet.envs.instructions import ENVS, has_hard_phrasings
from inclet.shared.methods import EMBEDDING_METHODS, METHOD_NAMES
from inclet.shared.methods import LOCAL_METHODS as LOCAL_METHODS  # re-exported: the trainer's modules import it here
from inclet.shared.schemas import EncodeRequest, default_n

# A built-in env's short name; its Gymnasium id (`inclet/ClevrRobot-v0`) is accepted wherever a name is.
EnvName = Annotated[
    Literal["clevr_robot", "franka_kitchen", "babyai_gotolocal"],
    BeforeValidator(lambda v: ENV_OF_ID.get(v, v) if isinstance(v, str) else v),
]
# What a run trains on: a built-in env's name, or any env's declaration (`inclet.envs.declaration`). Told apart by
# type, so that a bad declaration's errors name its own fields, not the names it is not.
EnvChoice = Annotated[
    Annotated[EnvName, Tag("name")] | Annotated[EnvDeclaration, Tag("declaration")],
    Discriminator(lambda v: "name" if isinstance(v, str) else "declaration"),
]
ENV_DESCRIPTION = (
    "A built-in env (`clevr_robot`, `franka_kitchen`, `babyai_gotolocal`; Gymnasium ids are accepted too), or "
    "the declaration of any language-conditioned Gymnasium env (README: Your own environment)."
)
# Every method, from the one registry (`inclet.shared.methods`), which also says which are LOCAL_METHODS (computed
# here, no encoder) and EMBEDDING_METHODS (read through a linear layer by default); a Literal for validation.
MethodName = Literal[METHOD_NAMES]  # type: ignore[valid-type]
METHODS: tuple[str, ...] = METHOD_NAMES
# Paper's budgets (Table 2), the default of `total_steps` when a request gives none.
PAPER_STEPS = {"clevr_robot": 2_500_000, "franka_kitchen": 4_500_000}


def env_label(env: str | dict[str, Any]) -> str:
    """The name of the env a saved config or grid names: a built-in's name, or its declaration's `name`."""
    return env if isinstance(env, str) else str(env["name"])


def paper_steps(env: Any) -> int:
    """The paper's step budget for the env named `env` (CLEVR-Robot's for an env it did not train on, a
    declaration, or none given)."""
    return PAPER_STEPS.get(env if isinstance(env, str) else "clevr_robot", PAPER_STEPS["clevr_robot"])


class PPOConfig(BaseModel):
    """SB3 PPO settings. One update uses `batch_size * n_minibatches` transitions summed over all envs."""

    model_config = ConfigDict(extra="forbid")

    learning_rate: float = Field(
        1e-3, gt=0, description="Adam step size, policy and value (Table 2: 3e-4, slower: bench/ppo_study.md)."
    )
    batch_size: int = Field(256, ge=2, description="Minibatch size (Table 2: 128).")
    n_minibatches: int = Field(
        8, ge=1, description="Minibatches per epoch; rollout = batch_size * this (Table 2: 160, a 20,480 rollout)."
    )
    n_epochs: int = Field(10, ge=1, description="Passes over each rollout (SB3 default; the paper is silent).")
    gamma: float = Field(0.99, gt=0, le=1)
    gae_lambda: float = Field(0.95, gt=0, le=1)
    clip_range: float = Field(0.2, gt=0)
    ent_coef: float = Field(0.01, ge=0, description="Entropy coefficient (Table 2: 0.1).")
    normalize_reward: bool = Field(
        True,
        description="Scale rewards by a running std of the discounted return (VecNormalize); the raw +100/-10 "
        "terminal rewards otherwise dwarf the shaping and slow the value net (Table 2 is silent: off there).",
    )
    vf_coef: float = Field(0.5, ge=0)
    max_grad_norm: float = Field(0.5, gt=0)
    pi_layers: list[int] = Field([32, 64, 64], min_length=1, description="Policy net, tanh (Table 2).")
    vf_layers: list[int] = Field([32, 64, 64], min_length=1, description="Value net, tanh, separate (Table 2).")

    @property
    def rollout_size(self) -> int:
        return self.batch_size * self.n_minibatches


def _wire_field(name: str) -> Any:
    """The encoder request's own field (type, bounds, default, description): the two cannot drift apart."""
    return Annotated[EncodeRequest.model_fields[name].annotation, EncodeRequest.model_fields[name]]


class EncoderOptions(BaseModel):
    """Options sent with every encode request, declared by the encoder's `EncodeRequest` (its bounds included:
    `n=20` is refused here, not by the encoder once the run has started)."""

    model_config = ConfigDict(extra="forbid")

    k: _wire_field("k")  # type: ignore[valid-type]
    n: _wire_field("n")  # type: ignore[valid-type]
    seed: _wire_field("seed")  # type: ignore[valid-type]
    projection_seed: _wire_field("projection_seed")  # type: ignore[valid-type]


@dataclass(frozen=True)
class Preset:
    """A named configuration under a run's explicit fields: the method a run trains when it names none, how the
    policy reads that method's vectors (`read`, for runs of the preset's own method), and run settings for every
    run of the preset (`settings`). Explicit values always win."""

    description: str
    method: str
    read: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)

    def defaults(self, method: Any) -> dict[str, Any]:
        """What the preset fills in a run that names `method` (None: the preset's own)."""
        own = method is None or method == self.method
        return {"method": self.method, **self.settings, **(self.read if own else {})}


PRESETS: dict[str, Preset] = {
    # This project's choice, on the train instructions' held-out phrasings of both envs and four generation seeds
    # (CHANGELOG; bench/representation_levers.md); its policy reads 16 principal components (bench/figure3.md).
    "recommended": Preset(
        "inclet-grounded-onepass read through 16 principal components, this project's PPO settings",
        "inclet-grounded-onepass",
        read={"vector_components": 16},
    ),
    # The paper as printed: InCLET's own definition and Table 2's PPO (a 20,480-transition rollout of 128 x 160,
    # entropy 0.1, raw rewards); the paper's code evaluates with sampled actions, as every preset does.
    "paper": Preset(
        "the paper's inclet (random projection to k=16) with Table 2's PPO settings",
        "inclet",
        settings={
            "n_envs": 16,
            "ppo": {
                "learning_rate": 3e-4,
                "batch_size": 128,
                "n_minibatches": 160,
                "ent_coef": 0.1,
                "normalize_reward": False,
            },
        },
    ),
}
DEFAULT_PRESET = "recommended"
# Names earlier versions wrote into config.json; a saved config names every field, so the preset fills nothing.
_PRESET_ALIASES = {"default": "recommended", "paper-table2": "paper"}


def preset_name(name: Any) -> Any:
    """The preset's current name (`name` itself unless it is an earlier name)."""
    return _PRESET_ALIASES.get(name, name) if isinstance(name, str) else name


PresetName = Annotated[Literal["recommended", "paper"], BeforeValidator(preset_name)]
assert set(PRESETS) == set(PresetName.__origin__.__args__)  # type: ignore[attr-defined]


def preset_line(config: "RunConfig") -> str:
    """One line saying which preset a run's unset fields came from, for the CLI and the logs."""
    preset = PRESETS[config.preset]
    own = "" if config.method == preset.method else f"; method {config.method} as asked"
    return f"preset {config.preset}: {preset.description}{own}"


# How encoder vectors are scaled. `unit` is read as `unit-norm`, its deprecated name, so older config.json files
# and requests load.
VectorScaling = Annotated[
    Literal["standardize", "unit-norm", "none"],
    BeforeValidator(lambda v: "unit-norm" if v == "unit" else v),
]


class RunConfig(BaseModel):
    """Everything that defines one training run; saved as `config.json` in the run folder."""

    model_config = ConfigDict(extra="forbid")

    preset: PresetName = Field(
        DEFAULT_PRESET,
        description="Named defaults under the explicit fields (`PRESETS`): `recommended`, or `paper` (the paper's "
        "method and PPO settings). `default` and `paper-table2`, their earlier names, are read as them.",
    )

    env: EnvChoice = Field(description=ENV_DESCRIPTION)
    method: MethodName = Field(
        PRESETS[DEFAULT_PRESET].method,
        description="Task representation: an encoder method, `onehot` or `oracle`; unset: the preset's.",
    )
    total_steps: int = Field(description="Environment steps to train for (rounded up to whole rollouts).", gt=0)
    seed: int = Field(0, ge=0, description="Seed of PPO, the envs and the evaluation episodes.")
    n_envs: int = Field(16, ge=1, le=256, description="Envs stepped side by side; each rollout takes n_steps of each.")
    vec_env: Literal["batched", "subproc", "dummy"] = Field(
        "batched",
        description="`batched`: every env in the run's process, the physics on `env_threads` threads; `subproc`: "
        "one forked process per env (for an env that is not thread-safe); `dummy`: in process, one at a time.",
    )
    env_threads: int | None = Field(
        None, ge=1, description="Threads stepping a batched env's physics; unset: one per CPU the run reserved."
    )
    tasks: list[str] | None = Field(None, description="Task ids to train and evaluate on; unset: all.")
    open_sample_episodes: int = Field(
        256,
        ge=1,
        description="An env declared without tasks (its instructions are open): episodes drawn before training, "
        "whose instructions are fetched at once and fit the vector scaling; any other is fetched when met.",
    )
    state_history: int = Field(
        1,
        ge=1,
        le=16,
        description="States the policy sees: the current one and the `state_history - 1` before it in the "
        "episode (zeros before its first). A short memory for a partially observed env, whose memoryless policy "
        "meets the same view in different places (BabyAI's egocentric grid).",
    )
    live_instructions: Literal["redraw", "wait"] = Field(
        "redraw",
        description="A training episode whose instruction has no vector yet (an open env's mission met in a "
        "rollout): `redraw`: its env draws another episode while the vector is fetched in the background, so the "
        "rollout never waits on the encoder (which episodes are redrawn then depends on the encoder's speed: the "
        "run is not bit-reproducible); `wait`: the rollout waits for the vector. Evaluation always waits.",
    )
    eval_every: int = Field(100_000, ge=0, description="Steps between evaluations; 0: final evaluation only.")
    eval_episodes: int = Field(40, ge=1, description="Episodes per split and evaluation.")
    eval_deterministic: bool = Field(
        False,
        description="Greedy actions during evaluation. Off by default, as in the paper's code: a greedy policy "
        "repeats a push that moves nothing (a ball against a wall) until the episode ends.",
    )
    eval_hard_part: Literal["none", "selection", "evaluation"] = Field(
        "none",
        description="At the end of training, also evaluate the policy told each phrasing of this part of the env's "
        "frozen hard-phrasings split (`inclet.envs.instructions.hard_phrasings`), class by class, on the train "
        "evaluation's seeds; written to `hard_phrasings.json`. `none`: not evaluated.",
    )
    checkpoint_every: int = Field(50_000, ge=1, description="Steps between checkpoints (also saved on stop).")
    vector_scaling: VectorScaling = Field(
        "unit-norm",
        description="Encoder vectors: `standardize`: each dimension standardised with train-instruction "
        "statistics; `unit-norm`: then divided by sqrt(dim), so every method's vector has norm about 1 like the "
        "oracle's one-hot (`unit` is accepted as an alias); `none`: as they are.",
    )
    vector_components: int | None = Field(
        None,
        ge=1,
        description="Encoder vectors, after standardising: projected on the first k principal axes of the train "
        "instructions' vectors (unit-norm then scales the projection to norm about 1), and read directly. "
        "Unset: every dimension (the recommended preset sets 16 for its own method).",
    )
    vector_input: Literal["auto", "linear", "direct"] = Field(
        "auto",
        description="How the policy reads the task vector: `linear`: through a trainable linear layer to "
        "`linear_dim` outputs; `direct`: as it is, into the first layer of the nets; `auto`: `linear` for the "
        "hidden-size embeddings (`EMBEDDING_METHODS`), `direct` for the others and for projected vectors "
        "(`vector_components`).",
    )
    linear_dim: int = Field(16, ge=1, description="Outputs of the task vector's linear layer (`vector_input`).")
    onehot_columns: Literal["all", "train"] = Field(
        "all",
        description="`onehot`: one column per distinct train and test string, as the paper codes it (a test "
        "string's column is never trained); `train`: one per train string, and an instruction outside them is "
        "the zero vector.",
    )
    vector_layers: list[int] = Field(
        [], description="Tanh layers on the task vector (after the linear layer of raw embeddings), before the nets."
    )
    task_columns_init: Literal["orthogonal", "zero"] = Field(
        "orthogonal",
        description="How the nets' first layer starts on the task vector's inputs: `orthogonal`: SB3's init over "
        "state and vector alike; `zero`: the state's inputs as a state-only net's and the vector's at zero, so "
        "every instruction starts from the same policy and learns only what its own inputs add.",
    )
    task_input_gain: float = Field(
        1.0,
        gt=0,
        description="The task vector is multiplied by this before the policy reads it. Adam moves each weight by "
        "about the learning rate whatever its gradient's scale, so a gain g makes the weights on the vector's "
        "inputs change the nets g times as fast (on the one-hot, g=10 learned slower: bench/onehot_study.md). With "
        "`task_columns_init=zero` the start is the same for any gain.",
    )
    ppo: PPOConfig = Field(default_factory=PPOConfig)
    encoder: EncoderOptions = Field(default_factory=EncoderOptions)
    encoder_url: str | None = Field(
        None, description="Encoder base URL; unset: the service's INCLET_TRAINER_ENCODER_URL."
    )
    encoder_deadline_s: float | None = Field(
        None, gt=0, description="Retry deadline per encoder request; unset: the service's."
    )

    vector_table: str | None = Field(
        None,
        description="JSON file {instruction: vector} fetched once for many runs (an experiment's); instructions "
        "missing from it are asked of the encoder. A relative path is read from the run folder, so an experiment "
        "folder can move.",
    )

    @model_validator(mode="before")
    @classmethod
    def _apply_preset(cls, data: Any) -> Any:
        """Fill what `data` leaves out: from its preset (`recommended` unless it names another), then from its env's
        declared defaults (`run_defaults`)."""
        if not isinstance(data, dict):
            return data
        name = preset_name(data.get("preset", DEFAULT_PRESET))
        if name in PRESETS:  # else the field's own validation names it
            data = merge_overrides(PRESETS[name].defaults(data.get("method")), data)
        return merge_overrides(_env_run_defaults(data.get("env")), data)

    @model_validator(mode="after")
    def _check(self) -> "RunConfig":
        if self.ppo.rollout_size % self.n_envs:
            raise ValueError(
                f"n_envs={self.n_envs} must divide the rollout size batch_size*n_minibatches={self.ppo.rollout_size}"
            )
        if self.encoder.n is None:  # the encoder's default for the method, written down in config.json
            self.encoder.n = default_n(self.method)
        declaration = self.declaration
        if self.tasks is not None:
            known = {t.id for t in declaration.task_list()}
            unknown = [t for t in self.tasks if t not in known]
            if unknown or not self.tasks:
                raise ValueError(f"unknown tasks {unknown} for {self.env_name}; known: {sorted(known)}")
        if self.eval_hard_part != "none" and not has_hard_phrasings(self.env_name):
            raise ValueError(f"eval_hard_part: {self.env_name} has no hard-phrasings split; those of {list(ENVS)} do")
        if self.eval_hard_part != "none" and self.method == "onehot":
            raise ValueError("eval_hard_part: a one-hot codes only the env's own instruction strings, not others")
        if self.vector_components is not None and self.vector_scaling == "none":
            raise ValueError("vector_components projects standardised vectors: set a vector_scaling other than none")
        parsed_oracle = self.method == "oracle" and declaration.mission_parts
        if declaration.open and self.method in ("oracle", "onehot") and not parsed_oracle:
            raise ValueError(
                f"{self.method} codes the env's declared tasks and phrasings (or, for the oracle, its "
                f"mission_parts); {self.env_name} declares none"
            )
        return self

    @property
    def declaration(self) -> EnvDeclaration:
        """The env's declaration: the run's own, or the built-in one its name stands for."""
        return resolve(self.env)

    @property
    def env_name(self) -> str:
        return self.declaration.name

    @property
    def gym_id(self) -> str:
        return self.declaration.gym_id

    @property
    def n_steps(self) -> int:
        """Steps per env per rollout."""
        return self.ppo.rollout_size // self.n_envs

    @property
    def vector_linear_dim(self) -> int | None:
        """Outputs of the linear layer the policy puts on the task vector, or None when it reads it directly."""
        embedding = self.method in EMBEDDING_METHODS and self.vector_components is None
        linear = self.vector_input == "linear" or (self.vector_input == "auto" and embedding)
        return self.linear_dim if linear else None

    def encode_options(self) -> EncodeOptions:
        """What the run asks the encoder for with each batch of instructions."""
        return EncodeOptions(method=self.method, **self.encoder.model_dump())


def _env_run_defaults(env: Any) -> dict[str, Any]:
    """The run settings an env declares it trains best with; none where `env` is not (yet) a valid env."""
    try:
        if isinstance(env, str):
            return builtin(ENV_OF_ID.get(env, env)).run_defaults
        return (env if isinstance(env, EnvDeclaration) else EnvDeclaration.model_validate(env)).run_defaults
    except (ValueError, TypeError):  # the field's own validation says what is wrong
        return {}


def merge_overrides(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """`base` with `overrides` applied; nested dicts (e.g. `ppo`) merge key by key."""
    merged = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge_overrides(merged[key], value)
        else:
            merged[key] = value
    return merged


def refuse_owned_fields(overrides: dict[str, Any], owners: dict[str, str]) -> dict[str, Any]:
    """`overrides` as given, or a ValueError when they set a `RunConfig` field that a request's own field sets.

    `owners` maps each such field to the request field that sets it: `{"seed": 5}` beside `seeds: [0, 1, 2]`
    would otherwise train the same run three times.
    """
    clash = sorted(set(overrides) & set(owners))
    if clash:
        fields = ", ".join(f"{name!r} (use {owners[name]!r})" for name in clash)
        raise ValueError(f"overrides may not set {fields}: the request's own field sets it")
    return overrides
