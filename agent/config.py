"""Experiment configuration: the one set of pydantic models, loaded from YAML.

Every length is in metres, every angle in radians, except YAML fields whose name ends in
`_deg` (converted here, once). Gains keep their paper names (Table V.1): k_c, k_f, k_a,
K_theta, alpha_bar, alpha_lower, rho1, rho2, R, r. Where the paper is ambiguous the choice
is documented in docs/decisions.md.
"""

from __future__ import annotations

import math
import re
import types
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Finite = Annotated[float, Field(allow_inf_nan=False)]
# Physical bounds (issue 11): a value outside them is a typo, never an experiment.
Radius = Annotated[float, Field(gt=0.0, le=100.0, allow_inf_nan=False)]  # [m]
RateHz = Annotated[float, Field(gt=0.0, le=1000.0, allow_inf_nan=False)]  # [Hz]
DurationS = Annotated[float, Field(gt=0.0, le=86_400.0, allow_inf_nan=False)]  # [s], a day
DeadmanS = Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False)]  # [s]
MAX_TICKS = 1_000_000  # duration_s · rate_hz: 2.8 h at 100 Hz; bounds the simulator's arrays

WHEEL_BASE_M = {"create1": 0.258, "create2": 0.235}  # libcreate axleLength


PEER_SCOPE_LEAD_S = 0.5
"""[s] bound on the time from a peer entering peer_scope_m to its first state arriving: the
rescope period, the subscription's propagation and state_every frames, with room to spare."""


class ConfigError(Exception):
    """A configuration file that cannot be used; the message names file, field and problem."""


def _scalar_kinds(annotation: Any) -> set[type]:
    """The scalar types (bool, int, float, str) a field annotation admits, through Optional,
    unions, Annotated and the items of tuple/list."""
    origin = get_origin(annotation)
    if origin is Annotated:
        return _scalar_kinds(get_args(annotation)[0])
    if origin in (Union, types.UnionType, tuple, list):
        return set().union(*(_scalar_kinds(a) for a in get_args(annotation) if a is not ...))
    return {annotation} & {bool, int, float, str}


def _strict_scalar(value: Any, kinds: set[type]) -> str | None:
    """Why `value` must not be coerced into a field of these kinds, or None (issue 11: YAML
    `k_f: true` or `k_f: "1.0"` used to become 1.0). Ints stay welcome in float fields."""
    if isinstance(value, list | tuple):
        return next((why for v in value if (why := _strict_scalar(v, kinds))), None)
    numeric = kinds & {int, float}
    if isinstance(value, bool):
        if numeric and bool not in kinds:
            return f"expected a number, got the boolean {str(value).lower()}"
    elif isinstance(value, str):
        if str not in kinds and (numeric or bool in kinds):
            what = "a number" if numeric else "true or false"
            return f"expected {what}, got the string {value!r} (write it without quotes)"
    elif isinstance(value, int | float) and bool in kinds and not numeric:
        return f"expected true or false, got {value!r}"
    elif isinstance(value, float) and int in kinds and float not in kinds and value != int(value):
        return f"expected a whole number, got {value!r}"
    return None


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    @field_validator("*", mode="before")
    @classmethod
    def _no_coercion(cls, value: Any, info: ValidationInfo) -> Any:
        field = cls.model_fields.get(info.field_name or "")
        if field is not None:
            why = _strict_scalar(value, _scalar_kinds(field.annotation))
            if why:
                raise ValueError(why)
        return value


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
    k_p: PositiveFloat = Field(1.0, description="Missing from Table V.1; docs/maths.md §5 uses 1.")
    alpha_bar: NonNegFloat = Field(1.0, description="λ2 threshold of IV.3b.")
    alpha_bar_det: NonNegFloat = Field(20.0, description="det M threshold of IV.2.")
    alpha_lower: NonNegFloat = Field(0.0, description="Lower det M bound of IV.2.")
    rho1: Radius = 0.7
    rho2: Radius = 2.3
    R: Radius = 0.7
    r: Radius = 0.4
    lambda_floor: PositiveFloat = Field(0.25, description="Floor on λ̂2 inside β2 (|β2| bound).")
    local_graph: Literal["induced", "star"] = "induced"
    weight_floor: PositiveFloat = Field(1e-12, description="Clip of k–j weights in G_k.")

    @model_validator(mode="after")
    def _ordered(self) -> ControlConfig:
        if not self.rho1 < self.rho2:
            raise ValueError(f"rho1 ({self.rho1}) must be < rho2 ({self.rho2})")
        if not self.r < self.R:
            raise ValueError(f"r ({self.r}) must be < R ({self.R})")
        if self.k_a > 0 and self.rho2 <= self.R:
            raise ValueError(f"R ({self.R}) must be < rho2 ({self.rho2}) when k_a > 0: a robot "
                             "inside the avoidance radius must be a neighbour (IV.14-IV.16)")
        if self.mode == "centralized" and not self.alpha_lower < self.alpha_bar_det:
            raise ValueError("alpha_lower must be < alpha_bar_det")
        return self


class LimitsConfig(_Model):
    v_max: PositiveFloat = Field(0.3, description="[m/s] saturation of v (IV.20).")
    omega_max: PositiveFloat = Field(3.0, description="[rad/s] saturation of ω (IV.20).")
    wheel_speed_max: PositiveFloat = Field(0.5, description="[m/s] Create wheel limit.")


class EstimatorConfig(_Model):
    """How each agent estimates λ2 (docs/estimators.md compares the kinds).

    kind linkstate: every agent floods the freshest position of every robot and computes λ2
    of the graph it knows exactly. kind yang: the paper's Yang et al. estimator (docs/maths.md
    §1; gains below are the 100 Hz recommended set), in numbered rounds: round r + 1 of an
    agent uses its neighbours' round-r states, so delay stretches time but changes nothing.
    kind power: Yang's power iteration as one exact step a round in the same rounds
    (agent.core.power; no gains; docs/decisions.md §51).
    """

    kind: Literal["linkstate", "yang", "power"] = Field(
        "linkstate", description="linkstate (exact λ2 from flooded positions), yang (paper), "
        "or power (Yang's power iteration as one exact step a round: local, timing-proof)."
    )
    linkstate_max_age_s: PositiveFloat = Field(
        0.5, description="[s] a view entry older than this (in mocap frames) leaves the graph."
    )
    round_timeout_s: PositiveFloat = Field(
        0.5,
        description="[s] yang, power: how long a round waits for a silent neighbour before it goes "
        "on without it (the estimate is then flagged stale).",
    )
    candidate_margin_m: NonNegFloat = Field(
        0.5,
        description="[m] yang, power: a peer last seen within rho2 + this is waited for in a "
        "round.",
    )
    health_tolerance: PositiveFloat = Field(
        0.2, description="yang, power: relative gap to a neighbour's λ̂2 that makes it untrusted."
    )
    audit: bool = Field(
        True,
        description="yang, power: also keep the link-state view and flag an estimate far from its "
        "λ2 (e.g. locked on λ3 after an eigenvalue crossing) as untrusted.",
    )
    audit_tolerance: PositiveFloat = Field(
        0.3, description="yang, power: relative gap to the view's λ2 that makes it untrusted."
    )
    power_window_rounds: Annotated[int, Field(ge=2, le=10_000)] = Field(
        20, description="power: rounds of the settling window (each round's estimate is the "
        "exact step's read-out, so the window counts rounds, not seconds)."
    )
    k1: PositiveFloat = 14.0
    k2: PositiveFloat = 2.0
    k3: PositiveFloat = 14.0
    gamma: PositiveFloat = 20.0
    K_P: PositiveFloat = 25.0
    K_I: PositiveFloat = 15.0
    substeps: Annotated[int, Field(ge=1, le=100)] = 1
    consensus: Literal["smooth", "binary", "weighted"] = Field(
        "smooth", description="Graph of the PI consensus (docs/maths.md §1.6)."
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


YANG_HOLD_S = 2.0
"""[s] the release hold of kind yang when release.hold_s is unset."""


class ReleaseConfig(_Model):
    """When a robot may start moving: after hold_s and once its estimate has settled."""

    hold_s: NonNegFloat | None = Field(
        None, description="[s] minimum warm-up before release; unset: by estimator (link state "
        "0 s, released once its view is complete; yang 2 s, then its settling test)."
    )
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
    jitter_ticks: Annotated[int, Field(ge=0, le=1000)] = Field(
        0, description="Extra delay of each message, uniform in 0..jitter_ticks ticks."
    )
    loss_probability: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.0
    log_every: Annotated[int, Field(ge=1)] = Field(1, description="Log every n-th tick.")


class FaultConfig(_Model):
    """Network faults injected on receipt of peer messages (tc netem in the application)."""

    delay_s: NonNegFloat = Field(0.0, description="[s] mean extra delay of each peer message.")
    jitter_s: NonNegFloat = Field(
        0.0, description="[s] the delay is uniform in delay_s ± jitter_s (never below 0)."
    )
    loss: Annotated[float, Field(ge=0.0, lt=1.0)] = Field(
        0.0, description="Probability that a peer message is dropped on receipt."
    )
    seed: Annotated[int, Field(ge=0)] = Field(0, description="Seed of the fault draws.")

    @property
    def active(self) -> bool:
        return self.delay_s > 0.0 or self.jitter_s > 0.0 or self.loss > 0.0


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
    peer_scope_m: NonNegFloat | None = Field(
        0.5,
        description="[m] real time: hear a peer's states only while the mocap puts it within "
        "the estimator's reach (max(rho2, R) + candidate_margin_m) + this; past reach + "
        "2·this its subscription is dropped, and it is avoided at its mocap position. "
        "null: hear every peer. Lockstep always hears every peer (docs/decisions.md §24).",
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
    faults: FaultConfig = Field(
        default_factory=FaultConfig, description="Injected delay, jitter and loss (testing)."
    )


class BridgeConfig(_Model):
    """Bridge options (deadman, loopback simulator). Hardware backends add their own keys
    (extra keys are allowed and handed to the backend factory)."""

    model_config = ConfigDict(extra="allow", frozen=True)

    backend: str = Field("loopback", description="loopback | create.")
    deadman_s: DeadmanS = Field(
        0.2, description="[s] zero the wheels when no fresh command came for this long."
    )
    integration_hz: Annotated[float, Field(ge=100.0, le=10_000.0)] = Field(
        200.0, description="[Hz] loopback integration rate (real-time clock)."
    )
    truth_hz: RateHz = Field(100.0, description="[Hz] loopback true-pose publication.")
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

    source: str = Field("sim", description="sim | vicon-udp | replay | datastream.")
    rate_hz: RateHz | None = Field(None, description="[Hz] default: rate_hz.")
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
    rate_hz: RateHz = Field(100.0, description="[Hz] control and mocap rate.")
    state_every: Annotated[int, Field(ge=1, le=100)] = Field(
        1, description="Agents send their state (position, estimator) to peers on every "
        "state_every-th frame only (frame % state_every == 0), and command on every frame "
        "from their own fresh pose: fewer messages per robot (docs/decisions.md).")
    duration_s: DurationS = 60.0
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

    @model_validator(mode="after")
    def _bounded(self) -> ExperimentConfig:
        ticks = self.duration_s * self.rate_hz
        if self.n_ticks < 1:
            raise ValueError(
                f"duration_s x rate_hz = {self.duration_s:g} s x {self.rate_hz:g} Hz = "
                f"{ticks:.3g} ticks; need at least one tick")
        if ticks > MAX_TICKS:
            raise ValueError(
                f"duration_s x rate_hz = {self.duration_s:g} s x {self.rate_hz:g} Hz = "
                f"{ticks:.3g} ticks; at most {MAX_TICKS:,} (shorten duration_s)")
        if self.state_every > 1 and self.estimator.kind == "yang":
            raise ValueError(
                f"state_every = {self.state_every} needs estimator.kind: linkstate; the Yang "
                "iteration uses every neighbour's state of every tick (with states every 2nd "
                "frame it lost a robot's release under 1 tick of delay and 30 % loss; "
                "docs/decisions.md §23)")
        scope = self.runtime.peer_scope_m
        lead = 2.0 * self.limits.v_max * PEER_SCOPE_LEAD_S
        if scope is not None and scope < lead:
            raise ValueError(
                f"runtime.peer_scope_m = {scope:g} m: two robots at v_max close "
                f"{lead:g} m in the {PEER_SCOPE_LEAD_S:g} s a new subscription may take to "
                "bring a peer's first state; use at least that, or null (hear every peer)")
        c_rho1 = self.estimator.consensus_rho1
        if c_rho1 is not None and not c_rho1 < self.control.rho2:
            raise ValueError(f"estimator.consensus_rho1 ({c_rho1}) must be < control.rho2 "
                             f"({self.control.rho2})")
        return self

    @model_validator(mode="after")
    def _paper_start_state(self) -> ExperimentConfig:
        """The start state the paper assumes: every pair farther apart than r (no collision at
        t = 0) and a connected start graph (an edge wherever d < ρ2, the support of the bump
        weight of eq. II.2), so that λ2(0) > 0."""
        pos = {r.id: (r.start.x, r.start.y) for r in self.robots}
        ids = sorted(pos)
        r_min, rho2 = self.control.r, self.control.rho2
        close = []
        for i, a in enumerate(ids):
            for b in ids[i + 1:]:
                d = math.dist(pos[a], pos[b])
                if d <= r_min:
                    close.append(f"robots {a} and {b} start {d:.3f} m apart")
        if close:
            raise ValueError(f"{'; '.join(close)}: closer than r = {r_min} m (a collision "
                             "at t = 0)")
        seen = {ids[0]}
        todo = [ids[0]]
        while todo:
            a = todo.pop()
            for b in ids:
                if b not in seen and math.dist(pos[a], pos[b]) < rho2:
                    seen.add(b)
                    todo.append(b)
        if len(seen) < len(ids):
            apart = sorted(set(ids) - seen)
            raise ValueError(f"the start graph is disconnected (an edge needs d < rho2 = "
                             f"{rho2} m): robots {sorted(seen)} cannot reach robots {apart}")
        return self

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def hold_s(self) -> float:
        """[s] the release hold in effect: release.hold_s, or the estimator's own when unset.

        Link state is exact once its view holds every robot, so it needs no warm-up; Yang's
        power iteration needs its settling window anyway, and 2 s keeps a start transient from
        passing for a settled estimate (docs/decisions.md §10, §31)."""
        if self.release.hold_s is not None:
            return self.release.hold_s
        return 0.0 if self.estimator.kind == "linkstate" else YANG_HOLD_S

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

    @property
    def mover_ids(self) -> list[int]:
        """Robots that are to be released: a goal, and not pinned (the `released` check)."""
        return [r.id for r in self.robots if r.goal is not None and not r.pinned]

    def with_overrides(
        self, source: str = "<overrides>", **sections: dict[str, Any]
    ) -> ExperimentConfig:
        """A copy with some fields replaced, e.g. with_overrides(sim={"oracle": True}).

        Validated like a file (parse_config): a bad value raises ConfigError naming `source`
        (e.g. "formation.yaml with --seed -1"), the field and the rule.
        """
        data = self.model_dump()
        for key, value in sections.items():
            if isinstance(value, dict) and isinstance(data.get(key), dict):
                data[key] = {**data[key], **value}
            else:
                data[key] = value
        return parse_config(data, source)


def _format_errors(source: str, err: ValidationError) -> str:
    """One line: source, then per problem the field, the rule and (for a scalar) the value."""
    parts = []
    for e in err.errors():
        where = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = re.sub(r"^(Value|Assertion) error, ", "", e["msg"])
        got = e.get("input")
        shown = "" if isinstance(got, dict | list | tuple) or e["type"] == "missing" \
            else f" (got {got!r:.60})"
        parts.append(f"{where}: {msg}{shown}")
    return f"{source}: " + "; ".join(parts)


def parse_config(data: Any, source: str = "<config>") -> ExperimentConfig:
    """Validate an already-parsed mapping; errors name the source, the field and the problem."""
    if data is None:
        raise ConfigError(f"{source}: the file is empty; an experiment needs at least name and "
                          "robots (`fiedler config show formation` is an example)")
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: expected a mapping at the top level, got {type(data).__name__}"
        )
    try:
        return ExperimentConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_errors(source, err)) from None


class StrictLoader(yaml.SafeLoader):
    """PyYAML's SafeLoader that refuses a duplicated key (a second `control:` would silently
    replace the first block) and reads 1e9 as a float (YAML 1.2; YAML 1.1 makes it a string)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, yaml.Node] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)  # type: ignore[no-untyped-call]
            if key in seen:
                first = seen[key].start_mark.line + 1
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r} (first at line {first})",
                    key_node.start_mark)
            seen[key] = key_node
        return super().construct_mapping(node, deep=deep)


StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def load_config(path: str | Path) -> ExperimentConfig:
    """Read and validate an experiment YAML file (UTF-8, no duplicated keys)."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{p}: is a directory, not an experiment YAML file")
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except OSError as err:
        raise ConfigError(f"{p}: cannot read ({err.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw[: err.start].count(b"\n") + 1
        raise ConfigError(f"{p}: not UTF-8 text (byte 0x{raw[err.start]:02x} on line {line}); "
                          "save the file as UTF-8") from None
    try:
        data = yaml.load(text, Loader=StrictLoader)  # a SafeLoader subclass
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(err, "problem", None) or str(err)
        raise ConfigError(f"{p}: invalid YAML{where}: {problem}") from None
    return parse_config(data, str(p))


def config_json_schema() -> dict[str, Any]:
    """The JSON Schema of an experiment file (`fiedler config schema`)."""
    return ExperimentConfig.model_json_schema()
