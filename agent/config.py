"""Experiment configuration: the one set of pydantic models, loaded from YAML.

Every length is in metres, every angle in radians, except YAML fields whose name ends in
`_deg` (converted here, once). Gains keep their paper names (Table V.1): k_c, k_f, k_a,
K_theta, alpha_bar, alpha_lower, rho1, rho2, R, r. Where the paper is ambiguous the choice
is documented in docs/decisions.md.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]

WHEEL_BASE_M = {"create1": 0.258, "create2": 0.235}  # libcreate axleLength


class ConfigError(Exception):
    """A configuration file that cannot be used; the message names file, field and problem."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class StartPose(_Model):
    x: Finite
    y: Finite
    theta_deg: Finite = 0.0

    @property
    def theta(self) -> float:
        return math.radians(self.theta_deg)


class RobotConfig(_Model):
    """One robot: id as in the paper (1..N), start pose, goal (None: no formation term)."""

    id: Annotated[int, Field(ge=1, le=999)]
    start: StartPose
    goal: tuple[Finite, Finite] | None = None
    pinned: bool = Field(False, description="Hold still (Section III: robot 1 stays put).")
    mocap_name: str | None = Field(None, description="VICON subject name; default create<id>.")
    model: Literal["create1", "create2"] = "create1"

    @property
    def subject(self) -> str:
        return self.mocap_name or f"create{self.id}"

    @property
    def wheel_base(self) -> float:
        return WHEEL_BASE_M[self.model]


class ControlConfig(_Model):
    """Controller gains by their paper names (Table V.1), plus the values the paper omits."""

    mode: Literal["decentralized", "centralized", "logdet"] = Field(
        "decentralized",
        description="decentralized: IV.3 with estimated λ2; centralized: IV.2 on det M; "
        "logdet: the Section III maximizer of log det M.",
    )
    k_c: NonNegFloat = 1.0
    k_f: NonNegFloat = 1.0
    k_a: NonNegFloat = 0.1
    K_theta: PositiveFloat = 5.0
    k_p: PositiveFloat = Field(1.0, description="Missing from Table V.1; algorithm.md §5 uses 1.")
    alpha_bar: NonNegFloat = Field(1.0, description="λ2 threshold of IV.3b.")
    alpha_bar_det: NonNegFloat = Field(20.0, description="det M threshold of IV.2.")
    alpha_lower: NonNegFloat = Field(0.0, description="Lower det M bound of IV.2.")
    rho1: PositiveFloat = 0.7
    rho2: PositiveFloat = 2.3
    R: PositiveFloat = 0.7
    r: PositiveFloat = 0.4
    lambda_floor: PositiveFloat = Field(0.25, description="Floor on λ̂2 inside β2 (|β2| bound).")
    local_graph: Literal["induced", "star"] = "induced"
    weight_floor: PositiveFloat = Field(1e-12, description="Clip of k–j weights in G_k.")

    @model_validator(mode="after")
    def _ordered(self) -> ControlConfig:
        if not self.rho1 < self.rho2:
            raise ValueError(f"rho1 ({self.rho1}) must be < rho2 ({self.rho2})")
        if not self.r < self.R:
            raise ValueError(f"r ({self.r}) must be < R ({self.R})")
        if self.mode == "centralized" and not self.alpha_lower < self.alpha_bar_det:
            raise ValueError("alpha_lower must be < alpha_bar_det")
        return self


class LimitsConfig(_Model):
    v_max: PositiveFloat = Field(0.3, description="[m/s] saturation of v (IV.20).")
    omega_max: PositiveFloat = Field(3.0, description="[rad/s] saturation of ω (IV.20).")
    wheel_speed_max: PositiveFloat = Field(0.5, description="[m/s] Create wheel limit.")


class EstimatorConfig(_Model):
    """Yang et al. λ2 estimator (algorithm.md §1); defaults are the 100 Hz recommended set."""

    k1: PositiveFloat = 14.0
    k2: PositiveFloat = 2.0
    k3: PositiveFloat = 14.0
    gamma: PositiveFloat = 20.0
    K_P: PositiveFloat = 25.0
    K_I: PositiveFloat = 15.0
    substeps: Annotated[int, Field(ge=1, le=100)] = 1
    consensus: Literal["smooth", "binary", "weighted"] = Field(
        "smooth", description="Graph of the PI consensus (algorithm.md §1.6)."
    )
    consensus_rho1: PositiveFloat | None = Field(
        None, description="Inner knot of the smooth consensus bump; default rho2 - 0.3."
    )
    lambda2_max: PositiveFloat | None = Field(
        None, description="Upper bound on λ2 used to validate gains; default N."
    )
    lambda_max: PositiveFloat | None = Field(
        None, description="Upper bound on λ_N of L and of the consensus graph; default N."
    )


class ReleaseConfig(_Model):
    """When a robot may start moving: after hold_s and once its estimate has settled."""

    hold_s: NonNegFloat = Field(2.0, description="[s] minimum warm-up before release.")
    window_s: PositiveFloat = Field(2.0, description="[s] window of the settling test.")
    tolerance: PositiveFloat = Field(0.01, description="Relative spread allowed in the window.")
    neighbor_tolerance: PositiveFloat = Field(0.01, description="Relative gap to neighbours.")


class SimConfig(_Model):
    """Reference-simulator options (ignored by the hardware runtime)."""

    dynamics: Literal["unicycle", "single_integrator"] = "unicycle"
    oracle: bool = Field(False, description="Feed the true λ2 instead of the estimate.")
    pose_noise_m: NonNegFloat = 0.0
    pose_noise_rad: NonNegFloat = 0.0
    delay_ticks: Annotated[int, Field(ge=0, le=1000)] = 0
    loss_probability: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.0
    log_every: Annotated[int, Field(ge=1)] = Field(1, description="Log every n-th tick.")


class RuntimeConfig(_Model):
    """Distributed-runtime options (issue 3; docs/runtime.md): fleet, clock, Zenoh, timeouts."""

    fleet: str | None = Field(
        None, description="Fleet namespace (key chunk); default: the experiment name."
    )
    clock: Literal["realtime", "lockstep"] = Field(
        "realtime", description="realtime (hardware) or lockstep (deterministic loopback)."
    )
    neighbor_max_age_s: PositiveFloat = Field(
        0.2,
        description="[s] a peer state computed from a mocap frame older than this "
        "(in frames: round(age·rate_hz)) is not used.",
    )
    own_pose_max_age_s: PositiveFloat = Field(
        0.1, description="[s] without a fresh own mocap pose the agent commands zero."
    )
    frame_max_age_s: PositiveFloat = Field(
        0.25,
        description="[s] real time: a mocap frame that waited longer than this (queued in the "
        "agent, or since the mocap published it; hosts' clocks synchronised) moves nothing: "
        "the agent ticks on it but commands zero (a frozen or lagging agent, issue 10).",
    )
    lockstep_timeout_s: PositiveFloat = Field(
        60.0,
        description="[s] wall time a lockstep participant waits for a peer that is still alive "
        "(a dead one is dropped at once by liveliness); past it the run is no longer "
        "deterministic and says so.",
    )
    start_timeout_s: PositiveFloat = Field(
        30.0, description="[s] wall time to wait for every process to come up."
    )
    status_hz: PositiveFloat = Field(4.0, description="[Hz] status publication rate.")
    diag_hz: PositiveFloat = Field(
        10.0, description="[Hz] rate of each agent's diagnostics messages (≤ rate_hz)."
    )
    zenoh_mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] = Field(default_factory=list, description="Zenoh listen endpoints.")
    connect: list[str] = Field(default_factory=list, description="Zenoh connect endpoints.")
    multicast_scouting: bool = Field(
        False, description="Zenoh multicast scouting (off: works without multicast)."
    )
    multicast_interface: str | None = Field(
        None, description="Interface for multicast scouting, e.g. 'eth0' (default auto)."
    )
    gossip: bool = Field(True, description="Zenoh gossip scouting (keep on in peer mode).")
    lease_ms: Annotated[int, Field(ge=500, le=600_000)] = Field(
        10_000,
        description="[ms] Zenoh link lease: how fast a frozen/partitioned peer is declared gone.",
    )
    zenoh_config: str | None = Field(
        None, description="Path to a Zenoh json5 config used as the base (passed through)."
    )


class BridgeConfig(_Model):
    """Bridge options (deadman, loopback simulator). Hardware backends add their own keys
    (extra keys are allowed and handed to the backend factory)."""

    model_config = ConfigDict(extra="allow", frozen=True)

    backend: str = Field("loopback", description="loopback | virtual-create | create.")
    deadman_s: PositiveFloat = Field(
        0.2, description="[s] zero the wheels when no fresh command came for this long."
    )
    integration_hz: Annotated[float, Field(ge=100.0, le=10_000.0)] = Field(
        200.0, description="[Hz] loopback integration rate (real-time clock)."
    )
    truth_hz: PositiveFloat = Field(100.0, description="[Hz] loopback true-pose publication.")
    actuation_delay_s: NonNegFloat = Field(
        0.0, description="[s] loopback: delay between a command and the wheels."
    )
    dead_zone_m_s: NonNegFloat = Field(
        0.0, description="[m/s] loopback: wheel speeds below this do not move the wheel."
    )


class MocapConfig(_Model):
    """Mocap adapter options. The simulated source's fields are here; VICON sources add
    their own keys (extra keys are allowed and handed to mocap.sources)."""

    model_config = ConfigDict(extra="allow", frozen=True)

    source: str = Field("sim", description="sim | vicon-udp | replay.")
    rate_hz: PositiveFloat | None = Field(None, description="[Hz] default: rate_hz.")
    noise_m: NonNegFloat = Field(0.0, description="[m] sim: std of position noise.")
    noise_rad: NonNegFloat = Field(0.0, description="[rad] sim: std of heading noise.")
    latency_s: NonNegFloat = Field(0.0, description="[s] sim: capture-to-publish latency.")
    dropout_probability: Annotated[float, Field(ge=0.0, lt=1.0)] = Field(
        0.0, description="sim: per-body, per-frame probability that an occlusion starts."
    )
    dropout_frames: Annotated[int, Field(ge=1, le=10_000)] = Field(
        1, description="sim: frames an occlusion lasts."
    )
    seed: Annotated[int, Field(ge=0)] | None = Field(None, description="sim noise seed.")


class PaperRef(_Model):
    table_column: str | None = Field(None, description="Column of Table V.1, e.g. 'Exp 4'.")
    text_experiment: str | None = Field(None, description="Which experiment of the text.")
    notes: str = ""


class SecurityConfig(_Model):
    """Fleet credentials (issue 10; docs/security.md). Off (plain TCP, anyone on the network
    may read and publish) unless `credentials` is set."""

    credentials: str | None = Field(
        None,
        description="Directory made by `fiedler keys init DIR --config CONFIG` (relative: to "
        "this YAML file's folder). Set: every process uses mutually authenticated TLS "
        "(tls/ endpoints) and the fleet's access-control rules, and refuses to start "
        "without a valid certificate.",
    )


class ExperimentConfig(_Model):
    """One experiment: robots, gains, estimator, timing. The root of every YAML file."""

    name: str
    description: str = ""
    paper: PaperRef = PaperRef()
    robots: list[RobotConfig] = Field(min_length=2)
    control: ControlConfig = ControlConfig()
    limits: LimitsConfig = LimitsConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    release: ReleaseConfig = ReleaseConfig()
    rate_hz: PositiveFloat = Field(100.0, description="[Hz] control and mocap rate.")
    duration_s: PositiveFloat = 60.0
    seed: Annotated[int, Field(ge=0)] = 0
    sim: SimConfig = SimConfig()
    runtime: RuntimeConfig = RuntimeConfig()
    bridge: BridgeConfig = BridgeConfig()
    mocap: MocapConfig = MocapConfig()
    security: SecurityConfig = SecurityConfig()

    @field_validator("robots")
    @classmethod
    def _unique_ids(cls, robots: list[RobotConfig]) -> list[RobotConfig]:
        ids = [r.id for r in robots]
        if len(set(ids)) != len(ids):
            raise ValueError(f"robot ids must be unique, got {ids}")
        names = [r.subject for r in robots]
        if len(set(names)) != len(names):
            raise ValueError(f"mocap names must be unique, got {names}")
        return sorted(robots, key=lambda r: r.id)  # peers are always handled in id order

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def n_ticks(self) -> int:
        return int(round(self.duration_s * self.rate_hz))

    def robot(self, robot_id: int) -> RobotConfig:
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise ConfigError(f"no robot with id {robot_id}; ids are {[r.id for r in self.robots]}")

    @property
    def robot_ids(self) -> list[int]:
        return [r.id for r in self.robots]

    def with_overrides(self, **sections: dict[str, Any]) -> ExperimentConfig:
        """A copy with some fields replaced, e.g. with_overrides(sim={"oracle": True})."""
        data = self.model_dump()
        for key, value in sections.items():
            if isinstance(value, dict) and isinstance(data.get(key), dict):
                data[key] = {**data[key], **value}
            else:
                data[key] = value
        return ExperimentConfig.model_validate(data)


def _format_errors(source: str, err: ValidationError) -> str:
    lines = [f"{source}: {err.error_count()} problem(s) in the experiment config"]
    for e in err.errors():
        where = ".".join(str(p) for p in e["loc"]) or "(top level)"
        lines.append(f"  - {where}: {e['msg']} (got {e.get('input')!r:.60})")
    return "\n".join(lines)


def parse_config(data: Any, source: str = "<config>") -> ExperimentConfig:
    """Validate an already-parsed mapping; errors name the source, the field and the problem."""
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: expected a mapping at the top level, got {type(data).__name__}"
        )
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(source, err)) from None


def load_config(path: str | Path) -> ExperimentConfig:
    """Read and validate an experiment YAML file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except OSError as err:
        raise ConfigError(f"{p}: cannot read ({err.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(err, "problem", None) or str(err)
        raise ConfigError(f"{p}: invalid YAML{where}: {problem}") from None
    return parse_config(data, str(p))


def config_json_schema() -> dict[str, Any]:
    """The JSON Schema of an experiment file (`fiedler config schema`)."""
    return ExperimentConfig.model_json_schema()
