"""Request and response models of the REST API: bounds, units and examples in one place.

Families, as in FastAPI's full-stack template: ``*Choice``/``*Update``/``*Request`` come in,
``*Out``/``*Info`` go out. The gains of each controller are *its own* pydantic model
(``controlcore.controllers``) and references are ``controlcore.references.ReferenceSpec``, so
validation, the OpenAPI schema, the web form and the CLI share one definition.

Every float that comes in refuses NaN and ±inf (JSON has neither, but Python's parser accepts
``NaN``, ``Infinity`` and ``1e400``), and every model refuses unknown fields.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, create_model, field_validator

from controlcore.controllers import controller_classes
from controlcore.references import REFERENCE_KINDS, ReferenceSpec

__all__ = [
    "union_tags",
    "ErrorBody",
    "HealthOut",
    "ControllerInfo",
    "ControllerChoice",
    "ControllerOut",
    "GainsPatch",
    "ReferenceSpec",
    "RunRequest",
    "RunOut",
    "ModeOut",
    "ResetRequest",
    "HomeOut",
    "StateOut",
    "ModelUpdate",
    "ModelOut",
    "RunMeta",
    "SampleSchemaOut",
    "SimulateRequest",
    "SimulateOut",
    "LeaseRequest",
    "LeaseOut",
    "LeaseInfo",
]


_CONTROLLERS = controller_classes()


def union_tags() -> set[str]:
    """Tags of the discriminated unions (pydantic puts them in error locations)."""
    return set(_CONTROLLERS) | set(REFERENCE_KINDS)


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class _Out(BaseModel):
    model_config = ConfigDict(extra="allow")


# --- errors -----------------------------------------------------------------------------
class ErrorBody(_Out):
    """Every 4xx/5xx answer."""

    code: str = Field(description="invalid, conflict, not_found, unauthorized, forbidden, ...")
    message: str
    field: str | None = Field(None, description="The offending field, dotted (gains.kp).")
    errors: list[dict[str, Any]] | None = None
    holder: str | None = Field(None, description="Lease errors: who holds the lease.")

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "code": "invalid",
                    "message": "gains.kp: Input should be a finite number",
                    "field": "gains.kp",
                }
            ]
        }
    )


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorBody, "description": "The operator lease is needed."},
    403: {"model": ErrorBody, "description": "The token is not the current lease."},
    404: {"model": ErrorBody, "description": "No such run, controller or reference kind."},
    409: {"model": ErrorBody, "description": "Not allowed in the current mode, or lease held."},
    413: {"model": ErrorBody, "description": "Body over the size limit."},
    422: {"model": ErrorBody, "description": "A value is out of bounds or malformed."},
}


# --- health -----------------------------------------------------------------------------
class HealthOut(_Out):
    """The server answers; ``loop_alive`` and ``mode``/``reason`` say how its loop is."""

    status: Literal["ok", "stalled", "loop_down"] = Field(
        "ok",
        description="ok; stalled when the loop process lives but has run no cycle for 0.1 s "
        "(stopped or starved: mode and reason are as last known); loop_down when it is not "
        "running",
    )
    version: str = Field(examples=["0.1.0"])
    backend: str = Field(examples=["sim"])
    mode: str = Field(examples=["IDLE"], description="IDLE, RUNNING, FAULT or ESTOP")
    reason: str = Field("", description="why the mode was entered")
    loop_alive: bool = True
    uptime_s: float = Field(description="[s] since the server started")
    loop_cpu: int | None = Field(
        None,
        examples=[1],
        description="the CPU the loop process is pinned to (one lock file per CPU, so two "
        "servers on one machine never share it), or null when unpinned",
    )
    loop_cpu_note: str = Field("", description="why the loop is not pinned, when it is not")
    loop_isolation: dict[str, Any] | None = Field(
        None,
        examples=[
            {
                "level": "server",
                "loop_cpus": [1],
                "scheduler": "SCHED_FIFO 10",
                "server_kept_off": [1],
                "machine": "",
            }
        ],
        description="what keeps other work off the loop's CPU. level: machine (every other "
        "process moved off it through a cpuset: root and FLEXLAB_ISOLATE_CPU=1), server (this "
        "server's threads and processes off it), best_effort (every loop CPU is held by "
        "another server's loop: this loop shares the remaining CPUs, see loop_cpu_note) or off; "
        "loop_cpus: the loop process's affinity; scheduler: its policy; server_kept_off: the "
        "CPUs this server's other threads keep off; machine: what the cpuset did, or why not",
    )
    loop_cycle_age_s: float = Field(
        0.0, description="[s] since the loop's newest cycle started (about 0.001 when healthy)"
    )
    estop: dict[str, str | None] = Field(
        default_factory=dict,
        examples=[{"http": "http://127.0.0.1:40123/estop", "api": "/api/estop"}],
        description="Where to press E-STOP. http: the rig core's own listener (POST, no "
        "token, any origin), which bypasses this web server's requests, locks and database "
        "(null with the thread loop runner); api: POST /api/estop on this server",
    )
    storage: dict[str, Any] | None = Field(
        None,
        examples=[{"ok": True, "mode": "database", "error": None, "runs_ok": True}],
        description="The lab database and the data directory: ok; mode database, or memory "
        "(degraded: the queue is kept in memory and saved once the database answers); error; "
        "pending_writes; runs_ok (false: the data directory cannot take a run, runs get 507)",
    )


# --- controllers ------------------------------------------------------------------------
class ControllerInfo(_Out):
    """A control law and the JSON schema of its gains (units, bounds, defaults)."""

    name: str = Field(examples=["strain_feedback"])
    description: str
    gains_schema: dict[str, Any] = Field(description="JSON schema of the gains object")
    defaults: dict[str, Any] = Field(description="The gains used when none are given")


def _camel(name: str) -> str:
    return "".join(part.capitalize() for part in name.split("_"))


def _choice_model(name: str, cls: type) -> type[BaseModel]:
    gains_cls = cls.Gains
    return create_model(
        f"{_camel(name)}Choice",
        __config__=ConfigDict(extra="forbid", allow_inf_nan=False, title=f"{name}"),
        __doc__=f"{getattr(cls, 'description', name)}",
        name=(Literal[name], Field(description="controller name")),  # type: ignore[valid-type]
        gains=(
            gains_cls | None,
            Field(None, description="gains (omitted ones take their defaults)"),
        ),
        design_delay_s=(
            float | None,
            Field(
                None,
                ge=0.0,
                le=0.1,
                description="[s] the delay the controller's predictor assumes (None: the "
                "rig's); POST /api/simulate honours it, so holding it while varying the "
                "model's delay_s shows the delay margin in time",
            ),
        ),
    )


_CHOICES = tuple(_choice_model(name, cls) for name, cls in sorted(_CONTROLLERS.items()))


def _build_choice_union() -> Any:
    import functools
    import operator

    if not _CHOICES:
        return _GenericChoice
    union = functools.reduce(operator.or_, _CHOICES)
    if len(_CHOICES) == 1:
        return union
    return Annotated[union, Field(discriminator="name")]


class _GenericChoice(_In):
    name: str = Field(min_length=1, max_length=64)
    gains: dict[str, Any] | None = None


ControllerChoice = _build_choice_union()
"""A controller and its gains; the gains model depends on ``name``."""

CONTROLLER_EXAMPLE = {"name": "strain_feedback", "gains": {"kp": 3.0, "kv": 1.2, "g": 1.0}}


class ControllerOut(_Out):
    """The controller in use and all its gains."""

    name: str = Field(examples=["strain_feedback"])
    gains: dict[str, Any] = Field(examples=[{"kp": 3.0, "kv": 1.2, "g": 1.0}])
    margins: dict[str, Any] | None = Field(
        None,
        description="controlcore.margins on this rig (GET only): stable, spectral_radius, "
        "delay_margin_s [s], gain_margin, first_flexible_mode...",
    )


class GainsPatch(_In):
    """Some gains of the current controller, changed live (the others keep their values)."""

    gains: dict[str, Any] = Field(min_length=1, max_length=64, examples=[{"kp": 2.5}])

    model_config = ConfigDict(json_schema_extra={"examples": [{"gains": {"kp": 2.5}}]})


# --- run control ------------------------------------------------------------------------
class RunRequest(_In):
    """Start a run; without a duration it runs until stopped."""

    duration_s: float | None = Field(
        None, gt=0.0, le=3600.0, description="[s] stop by itself after this long", examples=[5.0]
    )
    home: bool = Field(
        True,
        description=(
            "home first (as POST /api/home: slow move to θ = 0, at rest), so every run starts "
            "from the same state; false starts from wherever the arm is"
        ),
    )


class ResetRequest(_In):
    """Leave FAULT/ESTOP; optionally put the simulated rig back at rest at θ = 0."""

    rig: bool = Field(
        False,
        description="also rebuild the simulated rig at rest at θ = 0 (sim only; 409 on hardware)",
    )


class HomeOut(_Out):
    """How the homing move ended (IDLE "homed" when it succeeded)."""

    mode: str = Field(examples=["IDLE"], description="mode after the move")
    reason: str = Field("", examples=["homed"])
    hub_angle_rad: float | None = Field(None, description="[rad] hub angle at the end")
    hub_rate_rad_s: float | None = Field(None, description="[rad/s] hub rate at the end")
    homing: dict[str, Any] = Field(
        default_factory=dict,
        description=(
            "the move: from_rad [rad] start angle, duration_s [s] of the minimum-jerk "
            "reference, timeout_s [s], torque_limit_nm [N m] torque cap, seq (first sample)"
        ),
    )


class RunOut(_Out):
    """The run that just started (or stopped)."""

    mode: str = Field(examples=["RUNNING"])
    run_id: int | None = Field(None, description="Id under /api/runs (recorded run)")
    loop_run: dict[str, Any] = Field(
        default_factory=dict, description="The loop's run record: start_seq, end_seq, duration_s"
    )


class ModeOut(_Out):
    mode: str = Field(examples=["ESTOP"])
    reason: str = ""


# --- state ------------------------------------------------------------------------------
class StateOut(_Out):
    """The latest sample, the supervisor's mode and reason, controller, timing."""

    mode: str = Field(examples=["IDLE"], description="IDLE, RUNNING, FAULT or ESTOP")
    reason: str = Field("", description="why the mode was entered")
    loop_alive: bool = Field(True, description="false: the loop is down (Reset restarts it)")
    recording: dict[str, Any] = Field(
        default_factory=dict,
        description="run_id being recorded (or null) and error: why recording stopped, if it did",
    )
    sample: dict[str, float | None] | None = Field(
        None,
        description="latest sample: t [s], hub_angle [rad], hub_rate [rad/s], tip_deflection "
        "[m], tip_angle [rad], root_moment [N m], strain_j [-], q_i [m], torque [N m], "
        "reference [rad], mode, exec_time [s], period_error [s]",
    )
    sample_seq: int | None = Field(None, description="loop sequence number of that sample")
    controller: dict[str, Any]
    reference: dict[str, Any]
    timing: dict[str, float | int | None] = Field(
        description="loop timing: rate_hz, cycles, overruns, period_error_p50/p99/max_s, "
        "exec_time_p50/p99_s"
    )
    run: dict[str, Any] = Field(description="the loop's last run and the recorded run id")
    transitions: list[dict[str, Any]] = Field(description="recent mode transitions")
    backend: dict[str, Any]
    lease: dict[str, Any] | None = None
    stream: dict[str, int]
    clock: dict[str, float | None] = Field(
        description="realtime_factor [-] (loop seconds per wall second over the last cycles), "
        "sample_t [s] of the latest sample and the server's monotonic clock [s] "
        "read together (lets a client on the same host relate sample times to its clock)"
    )


class SignalOut(_Out):
    name: str = Field(examples=["hub_angle"])
    unit: str = Field(examples=["rad"], description='SI unit; "1" = dimensionless')
    kind: str = Field(
        examples=["measured"], description="time, true, measured, estimate, command, status, timing"
    )
    description: str


class SampleSchemaOut(_Out):
    """The columns of a sample row, in order (``controlcore.signals.SampleSchema``)."""

    columns: list[SignalOut]
    width: int
    n_gauges: int
    n_modal: int
    modes: list[str] = Field(examples=[["q_0", "q_1", "q_2"]])
    strains: list[str] = Field(examples=[["strain_0", "strain_1", "strain_2"]])


# --- model ------------------------------------------------------------------------------
_Ratio = Annotated[float, Field(ge=0.0, lt=0.5)]


class ModelUpdate(_In):
    """Change the simulated rig (sim backend, while not running). Omitted fields keep their
    values."""

    n_modes: int | None = Field(None, ge=1, le=20, description="flexible modes simulated")
    payload_mass: float | None = Field(None, ge=0.0, le=2.0, description="[kg] at the tip")
    payload_inertia: float | None = Field(
        None, ge=0.0, le=0.05, description="[kg m^2] payload about its centre"
    )
    hub_inertia: float | None = Field(None, ge=1e-6, le=0.1, description="[kg m^2]")
    hub_friction: float | None = Field(
        None, ge=0.0, le=1.0, description="[N m s/rad] viscous hub friction"
    )
    damping_ratios: list[_Ratio] | None = Field(
        None, min_length=1, max_length=20, description="[-] modal damping ratios"
    )
    coulomb_friction_nm: float | None = Field(
        None, ge=0.0, le=1.0, description="[N m] dry friction at the hub"
    )
    backlash_rad: float | None = Field(None, ge=0.0, le=0.1, description="[rad] gear play")
    delay_s: float | None = Field(
        None, ge=0.0, le=0.05, description="[s] transport delay of the torque"
    )
    gauge_noise_v: float | None = Field(
        None, ge=0.0, le=1.0, description="[V] rms noise on each strain channel"
    )
    gauge_offset_v: float | None = Field(
        None, ge=-1.0, le=1.0, description="[V] constant offset on each strain channel"
    )
    gauge_filter_hz: float | None = Field(
        None, ge=0.0, le=20_000.0, description="[Hz] first-order anti-alias filter (0: none)"
    )
    encoder_counts_per_rev: int | None = Field(
        None, ge=4, le=1 << 24, strict=True, description="[counts/rev] after quadrature"
    )
    adc_bits: int | None = Field(
        None, ge=1, le=32, strict=True, description="[-] strain ADC resolution"
    )
    adc_range: float | None = Field(
        None, ge=1e-3, le=100.0, description="[V] symmetric range of the strain ADC"
    )
    motor: bool | None = Field(
        None, description="false: no motor model (ideal torque amplifier); true: the default one"
    )
    torque_constant_nm_per_a: float | None = Field(
        None, ge=1e-4, le=100.0, description="[N m/A] motor torque constant (switches it on)"
    )
    current_bandwidth_hz: float | None = Field(
        None, ge=1.0, le=100_000.0, description="[Hz] closed current loop (switches it on)"
    )
    voltage_limit_v: float | None = Field(
        None, ge=0.1, le=1000.0, description="[V] amplifier supply (switches the motor on)"
    )
    resistance_ohm: float | None = Field(
        None, ge=1e-3, le=1000.0, description="[ohm] winding resistance (switches it on)"
    )

    design: Any = Field(
        None,
        description=(
            "what the controllers and observers are designed on: 'truth' (the rig's own "
            "fields, the default), 'nominal' (the paper's beam and hub whatever the truth, "
            "with this rig's instruments), or an object of rig parameter fields "
            "(FlexLinkParams names, SI) over the rig's own"
        ),
        json_schema_extra={
            "anyOf": [
                {"type": "string", "enum": ["truth", "nominal"]},
                {"type": "object"},
                {"type": "null"},
            ]
        },
    )

    @field_validator("design", mode="before")
    @classmethod
    def _design(cls, v: Any) -> Any:
        # The shape only; SimRigConfig checks the fields and names the bad one (design.x).
        if v is None or v in ("truth", "nominal") or isinstance(v, dict):
            return v
        raise ValueError("design must be 'truth', 'nominal' or an object of rig fields")

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {"n_modes": 4, "payload_mass": 0.1, "backlash_rad": 0.005},
                {"payload_mass": 0.05, "design": "nominal"},
                {"delay_s": 0.0012, "gauge_noise_v": 0.005, "encoder_counts_per_rev": 4096},
            ]
        }
    )


class ModelOut(_Out):
    """The rig as simulated (or as the hardware reports itself) and the design model."""

    backend: str = Field(examples=["sim"])
    editable: bool = Field(description="PUT /api/model is possible (sim backend)")
    params: dict[str, Any] = Field(description="FlexLinkParams of the rig, SI")
    n_modes: int | None = None
    actuator: dict[str, Any] | None = None
    gauge_noise_v: float | None = None
    plant: dict[str, Any] | None = Field(None, description="the simulated plant's summary")
    design_model: dict[str, Any] = Field(description="what the estimator/controllers assume")


# --- runs -------------------------------------------------------------------------------
class RunMeta(_Out):
    """A recorded run's metadata (more keys than listed: events, transitions, metrics...)."""

    id: int
    status: str = Field(
        description="recording, finishing, then how it ended: complete (its duration "
        "elapsed), stopped, faulted, estopped; interrupted (the server died meanwhile)"
    )
    started_at: float = Field(description="[s] Unix time")
    ended_at: float | None = None
    n_samples: int | None = None
    cycles_executed: int | None = Field(None, description="loop cycles the run spanned")
    cycles_skipped: int | None = Field(None, description="deadlines skipped after overruns")
    rows_recorded: int | None = Field(None, description="rows in the CSV")
    samples_lost: int | None = Field(None, description="cycles executed but not recorded")
    csv_filename: str | None = Field(None, description="the CSV's name: run-000042.csv")
    controller: dict[str, Any] | None = None
    reference: dict[str, Any] | None = None
    metrics: dict[str, Any] | None = None


# --- simulate ---------------------------------------------------------------------------
class SimulateRequest(_In):
    """An experiment in virtual time on a copy of the rig; the live rig is not touched."""

    controller: ControllerChoice | None = Field(  # type: ignore[valid-type]
        None, description="default: the live controller and gains"
    )
    reference: ReferenceSpec | None = Field(None, description="default: the live reference")
    duration_s: float = Field(
        2.0, gt=0.0, le=600.0, description="[s] virtual time (capped by the server's setting)"
    )
    model: ModelUpdate | None = Field(None, description="changes to the live model's copy")
    decimate: int = Field(1, ge=1, le=1000, description="keep every N-th sample")
    fields: list[str] | None = Field(
        None, min_length=1, max_length=64, description="columns to return (default: all)"
    )

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "controller": CONTROLLER_EXAMPLE,
                    "reference": {"kind": "step", "amplitude": 1.57},
                    "duration_s": 3.0,
                    "decimate": 10,
                    "fields": ["t", "hub_angle", "tip_angle", "torque", "reference"],
                }
            ]
        }
    )


class SimulateOut(_Out):
    """The simulated run (``controlcore.experiment.run_experiment``): one array per column,
    final mode, metrics (``controlcore.analysis.run_metrics``)."""

    duration_s: float
    rate_hz: float
    decimate: int
    fields: list[str]
    signals: dict[str, list[float | None]] = Field(
        description="column name → samples (t [s] from the run's start)"
    )
    units: dict[str, str] = Field(
        default_factory=dict, description='column name → SI unit ("1": dimensionless)'
    )
    mode: str = Field(description="mode at the end (IDLE when the run completed)")
    reason: str
    transitions: list[dict[str, Any]]
    metrics: dict[str, Any]
    controller: dict[str, Any]
    reference: dict[str, Any]
    model: dict[str, Any]
    wall_time_s: float = Field(description="[s] how long the simulation took")


# --- lease ------------------------------------------------------------------------------
class LeaseRequest(_In):
    """Ask for the operator lease."""

    name: str = Field(min_length=1, max_length=64, pattern=r"^[^\x00-\x1f]+$", examples=["group 3"])


class LeaseOut(_Out):
    """The lease you hold: send ``Authorization: Bearer <token>`` on every change."""

    token: str
    holder: str
    ttl_s: float = Field(description="[s] renew (heartbeat) within this time")
    expires_in_s: float


class LeaseInfo(_Out):
    """Who holds the lease, if anyone (never the token)."""

    held: bool
    holder: str | None = None
    expires_in_s: float | None = None
    ttl_s: float
