"""C99 source of the controller, generated from an exported ONNX model file.

    write_sources("runtime/assets/ddpg_default.onnx", "runtime/assets/c")
    # -> cf_controller.h, cf_controller.c

The weights come from the model's initializers (``ActorWeights.from_onnx``), the period
and bounds from its metadata, the supervisor's thresholds from
``runtime.safety.supervisor.SupervisorConfig()`` and the safety envelope's numbers from
``runtime.safety.envelope.envelope_params`` of its ``envelope`` (so they cannot drift from the
Python supervisor: a config field without a C counterpart is a ``CodegenError`` naming it),
the fault names from the sources (``interfaces.can.codec``, ``interfaces.can.endpoint``,
``runtime.contracts``). The templates beside this module (``templates/*.in``) hold the C;
this module only fills them, deterministically: the same model gives the same bytes, and
the header states the model's sha256.

Floats are written as the shortest decimal that reads back as the same float32
(``c_float``), so the C holds exactly the model's numbers.

Generated code holds data, never text from outside: a model file is hostile input, and
anything copied from it into C would be compiled and run by ``ddpg-c`` and by firmware.
So every number is formatted here from a parsed float (the period by the one rule of
``runtime.control_period``, the bounds by a plain-decimal grammar), every piece of text
that reaches a comment is checked against a strict grammar (``C_METADATA``, ``comment_text``:
no ``*``, ``/``, ``?``, ``\\`` or control characters, so it can neither close the comment
nor form a trigraph or a line splice), and the model's file name is left out when it is
outside ``[A-Za-z0-9._+-]``. Metadata that breaks its grammar is a ``CodegenError``; every other
metadata key never enters the C. Beside the two files, ``cf_controller.sha256`` (in
``sha256sum -c`` format) records their hashes: ``ddpg-c`` builds only sources that match it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import re
from importlib import resources
from pathlib import Path
from string import Template

import numpy as np

from interfaces.can.codec import FAULT_OF_STATUS
from interfaces.can.endpoint import BUS_FAULT, OVERLOAD_FAULT
from runtime import constants as C
from runtime.common.atomic import write_text_atomic
from runtime.contracts import SOURCE_ERROR_FAULT, ControllerState
from runtime.control_period import PeriodError, dt_text, parse_dt_s
from runtime.safety import cruise as K
from runtime.safety.driver import DEFAULT_GAP, GAP_SETTINGS, AccState
from runtime.safety.envelope import REASONS as ENVELOPE_REASONS
from runtime.safety.envelope import EnvelopeConfig, EnvelopeParams, envelope_params
from runtime.safety.supervisor import SupervisorConfig
from train.export.weights import ActorWeights, WeightsError

HEADER = "cf_controller.h"
SOURCE = "cf_controller.c"
MANIFEST = "cf_controller.sha256"
"""The sha256 of the two generated files, ``sha256sum`` format (runtime.controllers.c_policy reads it)."""

COMMENT_TEXT = re.compile(r"[A-Za-z0-9_.,:;()\[\]{}<>=+' -]*")
"""What may stand inside a generated ``/* */`` comment: printable ASCII without ``*`` and ``/`` (which
could close it), ``?`` (trigraphs: ``??/`` is a backslash in C99), ``\\`` (a line splice), ``"``,
``#``, ``%``, ``&`` and control characters."""

C_METADATA: dict[str, tuple[re.Pattern[str], str]] = {
    "training_preset": (re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.,:()+ -]{0,199}"),
                        "a preset name (letters, digits, space and _ . , : ( ) + -, at most 200)"),
    "training_seed": (re.compile(r"-?[0-9]{1,20}"), "an integer"),
    "personality": (re.compile(r"[a-z][a-z0-9_]{0,31}"), "a lower-case identifier"),
}
"""The model metadata that the C states (in the header's comment), each with its grammar
(``re.fullmatch``) and the words for it. ``cf-export --from-onnx`` checks them too, so a re-export
never carries a value that the C generator would refuse."""
SIGNED_DECIMAL = re.compile(r"-?[0-9]+(\.[0-9]+)?")
"""The accel bounds' metadata: a plain ASCII decimal, maybe negative."""
FILE_NAME = re.compile(r"[A-Za-z0-9_.+-]{1,128}")
"""A model file name written into the C's comments; another name is left out."""
C_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,62}")

FAULT_NAMES: tuple[str, ...] = tuple(dict.fromkeys([*FAULT_OF_STATUS.values(), BUS_FAULT, OVERLOAD_FAULT,
                                                    SOURCE_ERROR_FAULT]))
"""``SensorReading.fault`` names the sources write, taken from where they are defined: the CAN
receiver's frame verdicts (interfaces.can.codec.FAULT_OF_STATUS: crc, dlc, counter, range,
stale_age, replayed, impossible_loss), its period verdicts (interfaces.can.endpoint: bus,
rx_overload) and a read that raised (runtime.contracts: source_error). Any other name is
CF_FAULT_OTHER in C; the supervisor treats every fault alike."""
FAULT_OTHER = "fault"
"""The C name of a fault outside FAULT_NAMES (the Python binding reports the reading's own name)."""

SUPERVISOR_REASONS: tuple[str, ...] = ("nonfinite", "negative_gap", "negative_speed", "out_of_range", "no_lead",
                                       "stale", "policy_nonfinite", "clamp", "collision_override")
"""The reasons ``runtime.safety.supervisor.Supervisor`` gives besides faults, in the order of its rules."""

SUPERVISOR_CONSTANTS: tuple[tuple[str, str, str], ...] = (
    ("stale_periods", "CF_STALE_PERIODS", "u"),
    ("recovery_frames", "CF_RECOVERY_FRAMES", "u"),
    ("fallback_accel_mps2", "CF_FALLBACK_ACCEL_MPS2", "f"),
    ("fallback_jerk_mps3", "CF_FALLBACK_JERK_MPS3", "f"),
    ("max_spacing_m", "CF_MAX_SPACING_M", "f"),
    ("max_speed_mps", "CF_MAX_SPEED_MPS", "f"),
    ("max_relative_speed_mps", "CF_MAX_RELATIVE_SPEED_MPS", "f"),
    ("collision_override", "CF_COLLISION_OVERRIDE_DEFAULT", "b"),
    ("override_brake_mps2", "CF_OVERRIDE_BRAKE_MPS2", "f"),
    ("override_reaction_s", "CF_OVERRIDE_REACTION_S", "f"),
    ("override_min_gap_m", "CF_OVERRIDE_MIN_GAP_M", "f"),
)
"""SupervisorConfig field -> C macro, and its kind (u: unsigned count, f: float, b: flag).
Every field must be here or be ``envelope`` (``supervisor_constants`` refuses a config with one more)."""

ENVELOPE_FIELDS: dict[str, str] = {
    "enabled": "CF_ENVELOPE_DEFAULT (cf_controller_set_option CF_OPTION_ENVELOPE)",
    "actuator_delay_s": "CF_ENV_DELAY_S, CF_ENV_RESPONSE_TIME_S, CF_ENV_HISTORY_PERIODS, CF_ENV_HAS_DELAY",
    "sensor_delay_s": "CF_ENV_DELAY_S, CF_ENV_RESPONSE_TIME_S, CF_ENV_HISTORY_PERIODS, CF_ENV_HAS_DELAY",
    "leader_brake_mps2": "CF_ENV_TWO_LEADER_BRAKE_MPS2",
    "follower_brake_mps2": "CF_ENV_TWO_FOLLOWER_BRAKE_MPS2, CF_ENV_BRAKE_HALF_*",
    "follower_accel_mps2": "CF_ENV_FOLLOWER_ACCEL_MPS2",
    "emergency_accel_mps2": "CF_ENV_EMERGENCY_ACCEL_MPS2, CF_ENVELOPE_ACCEL_MIN_MPS2",
    "gap_error_m": "CF_ENV_GAP_ERROR_M",
    "relative_speed_error_mps": "CF_ENV_RELATIVE_SPEED_ERROR_MPS",
    "min_gap_m": "CF_ENV_MIN_GAP_M",
    "slack_rate": "CF_ENV_KEEP_SHARE",
    "release_margin_m": "CF_ENV_RELEASE_MARGIN_M",
    "release_jerk_mps3": "CF_ENV_RELEASE_STEP_MPS2",
}
"""EnvelopeConfig field -> the C it becomes. The numbers are ``runtime.safety.envelope.EnvelopeParams`` (the
rule's float32 constants), each written as ``#define CF_ENV_<FIELD>``; every EnvelopeConfig field must be
here (``envelope_constants`` refuses a config with one more), and every EnvelopeParams field must be used by
the C template (else the C would lack a part of the rule)."""
ENVELOPE_C_REASONS: tuple[str, ...] = ("envelope_limit", "envelope_emergency", "envelope_release")
"""The envelope's reasons the C template names (CF_REASON_ENVELOPE_*), in runtime.safety.envelope.REASONS's order."""


CRUISE_CONSTANTS: tuple[tuple[str, str, float], ...] = (
    ("CF_CRUISE_GAIN_PER_S", "CRUISE_GAIN_PER_S", K.CRUISE_GAIN_PER_S),
    ("CF_CRUISE_DECEL_MIN_MPS2", "-CRUISE_DECEL_MPS2", -K.CRUISE_DECEL_MPS2),
    ("CF_CRUISE_MAX_SET_SPEED_MPS", "MAX_SET_SPEED_MPS", K.MAX_SET_SPEED_MPS),
    ("CF_CRUISE_NO_LEAD_GAP_M", "NO_LEAD_GAP_M", K.NO_LEAD_GAP_M),
    ("CF_CRUISE_STANDSTILL_MPS", "STANDSTILL_MPS", K.STANDSTILL_MPS),
    ("CF_CRUISE_LEAD_STOPPED_MPS", "LEAD_STOPPED_MPS", K.LEAD_STOPPED_MPS),
    ("CF_CRUISE_STOP_SPEED_MPS", "STOP_SPEED_MPS", K.STOP_SPEED_MPS),
    ("CF_CRUISE_STOP_GAP_M", "STOP_GAP_M", K.STOP_GAP_M),
    ("CF_CRUISE_STOP_ACCEL_MPS2", "STOP_ACCEL_MPS2", K.STOP_ACCEL_MPS2),
    ("CF_CRUISE_HOLD_GAP_M", "HOLD_GAP_M", K.HOLD_GAP_M),
    ("CF_CRUISE_HOLD_ACCEL_MPS2", "HOLD_ACCEL_MPS2", K.HOLD_ACCEL_MPS2),
    ("CF_CRUISE_LAUNCH_ACCEL_MPS2", "LAUNCH_ACCEL_MPS2", K.LAUNCH_ACCEL_MPS2),
    ("CF_ISO_ACCEL_MAX_MPS2", "ISO_ACCEL_MAX_MPS2", K.ISO_ACCEL_MAX_MPS2),
    ("CF_ISO_DECEL_MIN_MPS2", "-ISO_DECEL_MAX_MPS2", -K.ISO_DECEL_MAX_MPS2),
    ("CF_ISO_JERK_LOW_SPEED_MPS3", "ISO_JERK_LOW_SPEED_MPS3", K.ISO_JERK_LOW_SPEED_MPS3),
    ("CF_ISO_JERK_FROM_MPS", "ISO_JERK_SPEEDS_MPS[0]", K.ISO_JERK_SPEEDS_MPS[0]),
    ("CF_ISO_JERK_SPAN_MPS", "ISO_JERK_SPEEDS_MPS[1] - ISO_JERK_SPEEDS_MPS[0]",
     K.ISO_JERK_SPEEDS_MPS[1] - K.ISO_JERK_SPEEDS_MPS[0]),
    ("CF_ISO_JERK_DROP_MPS3", "ISO_JERK_HIGH_SPEED_MPS3 - ISO_JERK_LOW_SPEED_MPS3",
     K.ISO_JERK_HIGH_SPEED_MPS3 - K.ISO_JERK_LOW_SPEED_MPS3),
)
"""C macro, its expression over ``runtime.safety.cruise`` and its value: the cruise layer's numbers, each the float32
``cruise_step`` computes with (a difference worked out in float64 first, as there); every one must be used by
the C template (``cruise_constants`` checks it)."""


class CodegenError(ValueError):
    """The model cannot be turned into C; the message names the file and why."""


def _shown(text: str) -> str:
    """``text`` for a one-line message: its repr, cut at 60 characters."""
    r = repr(text)
    return r if len(r) <= 60 else r[:57] + "..."


def comment_text(text: str, what: str) -> str:
    """``text`` unchanged when it may stand inside a generated comment (``COMMENT_TEXT``); else CodegenError."""
    if COMMENT_TEXT.fullmatch(text) is None:
        raise CodegenError(f"{what} {_shown(text)} holds characters that may not enter a C comment")
    return text


def check_c_metadata(meta: dict[str, str], where: str) -> None:
    """CodegenError unless each key of ``C_METADATA`` that ``meta`` has matches its grammar."""
    for key, (grammar, words) in C_METADATA.items():
        if key in meta and grammar.fullmatch(meta[key]) is None:
            raise CodegenError(f"{where}: model metadata {key} {_shown(meta[key])} is not {words}; "
                               "refusing to write it into C")


def model_metadata(model, where: str) -> dict[str, str]:
    """The model's metadata_props as a dict; CodegenError for a key given twice (engines differ on
    which one wins)."""
    meta: dict[str, str] = {}
    for p in model.metadata_props:
        if p.key in meta:
            raise CodegenError(f"{where}: model metadata key {_shown(p.key)} appears twice")
        meta[p.key] = p.value
    return meta


def _identifier(name: str) -> str:
    if C_IDENTIFIER.fullmatch(name) is None:
        raise CodegenError(f"{_shown(name)} is not a C identifier")
    return name


def c_float(x: float) -> str:
    """``x`` as a C float literal: the shortest decimal that reads back as the same float32."""
    f = np.float32(x)
    if not np.isfinite(f):
        raise CodegenError(f"non-finite constant {x!r}")
    text = np.format_float_scientific(f, unique=True, trim="-", exp_digits=2)
    assert np.float32(text) == f, (x, text)
    return text + "f"


def c_macro_float(x: float) -> str:
    """``c_float`` for a #define: a negative value in parentheses, as macros should be."""
    text = c_float(x)
    return f"({text})" if text.startswith("-") else text


@functools.lru_cache(maxsize=None)
def _template(name: str) -> Template:
    return Template(resources.files("train.export").joinpath("templates", name).read_text(encoding="utf-8"))


def _rows(values: np.ndarray, per_line: int = 4, indent: str = "    ") -> str:
    items = [c_float(v) for v in np.asarray(values, dtype=np.float32).reshape(-1)]
    return ",\n".join(indent + ", ".join(items[i:i + per_line]) for i in range(0, len(items), per_line))


def supervisor_constants(config: SupervisorConfig) -> list[tuple[str, str, str]]:
    """(C macro, C value, Python field = value) for every field of ``config`` but its envelope."""
    fields = [f.name for f in dataclasses.fields(config) if f.name != "envelope"]
    known = [f for f, _, _ in SUPERVISOR_CONSTANTS]
    if sorted(fields) != sorted(known):
        raise CodegenError(f"SupervisorConfig fields {sorted(set(fields) ^ set(known))} have no C counterpart "
                           "(add them to train.export.codegen_c.SUPERVISOR_CONSTANTS and the C template)")
    out = []
    for field, macro, kind in SUPERVISOR_CONSTANTS:
        value = getattr(config, field)
        text = {"u": lambda v: f"{int(v)}u", "f": c_macro_float, "b": lambda v: "1" if v else "0"}[kind](value)
        out.append((macro, text, f"{field} = {value!r}"))
    return out


def envelope_constants(config: EnvelopeConfig, dt_s: float) -> list[tuple[str, str, str]]:
    """(C macro, C value, Python name = value) of the envelope's rule constants for ``config`` at the
    period ``dt_s``: ``envelope_params``'s fields, which the Python rule computes with too."""
    fields = sorted(f.name for f in dataclasses.fields(config))
    if fields != sorted(ENVELOPE_FIELDS):
        raise CodegenError(f"EnvelopeConfig fields {sorted(set(fields) ^ set(ENVELOPE_FIELDS))} have no C "
                           "counterpart (add them to runtime.safety.envelope.EnvelopeParams, "
                           "train.export.codegen_c.ENVELOPE_FIELDS and the C template)")
    if tuple(ENVELOPE_REASONS[1:]) != ENVELOPE_C_REASONS:
        raise CodegenError(f"runtime.safety.envelope.REASONS {ENVELOPE_REASONS[1:]} differ from the C template's "
                           f"{ENVELOPE_C_REASONS}")
    params = envelope_params(config, dt_s)
    used = set(re.findall(r"\bCF_ENV_[A-Z0-9_]+\b", _template("cf_supervisor.c.in").template))
    out = [("CF_ENVELOPE_DEFAULT", "1" if config.enabled else "0", f"enabled = {config.enabled!r}")]
    for f in dataclasses.fields(EnvelopeParams):
        macro, value = f"CF_ENV_{f.name.upper()}", getattr(params, f.name)
        if macro not in used:
            raise CodegenError(f"runtime.safety.envelope.EnvelopeParams.{f.name} is not used by the C template "
                               f"(train/export/templates/cf_supervisor.c.in has no {macro})")
        if isinstance(value, (bool, np.bool_)):
            text = "1" if value else "0"
        elif isinstance(value, (int, np.integer)):
            text = str(int(value))
        else:
            text = c_macro_float(value)
        out.append((macro, text, f"{f.name} = {value}"))
    return out


def cruise_constants() -> list[tuple[str, str, str]]:
    """(C macro, C value, runtime.safety.cruise name = value) of the cruise layer (``CRUISE_CONSTANTS``)."""
    used = set(re.findall(r"\bCF_(?:CRUISE|ISO)_[A-Z0-9_]+\b", _template("cf_supervisor.c.in").template))
    missing = [m for m, _, _ in CRUISE_CONSTANTS if m not in used]
    if missing:
        raise CodegenError(f"cruise constants {missing} are not used by the C template (cf_supervisor.c.in)")
    if tuple(K.MODES) != ("follow", "cruise", "stop", "hold", "launch") or \
            (K.MODE_FOLLOW, K.MODE_CRUISE, K.MODE_STOP, K.MODE_HOLD, K.MODE_LAUNCH) != tuple(range(5)):
        raise CodegenError(f"runtime.safety.cruise.MODES {K.MODES} differ from the C template's CF_CRUISE_MODE_*")
    if [s.name for s in AccState] != ["DISENGAGED", "ENGAGED", "GAS_OVERRIDE"] or \
            ControllerState.DISENGAGED != 3:
        raise CodegenError("runtime.safety.driver.AccState or ControllerState.DISENGAGED differ from the C template's")
    return [(m, c_macro_float(value), f"{name} = {value!r}") for m, name, value in CRUISE_CONSTANTS]


def _enum(prefix: str, names: list[str], count: str) -> str:
    lines = [f"    {_identifier(prefix + n.upper())}," for n in names] + [f"    {count}"]
    return "\n".join(lines)


def _cases(prefix: str, names: list[str]) -> str:
    return "\n".join(f'    case {_identifier(prefix + n.upper())}:\n        return "{_identifier(text)}";'
                     for n, text in names)


def _model_numbers(meta: dict[str, str], where: str) -> tuple[float, float, float]:
    """(dt_s, accel_min_mps2, accel_max_mps2) of the metadata: dt by the one period rule, the
    bounds plain decimals equal to the supervisor's."""
    missing = [k for k in ("dt_s", "accel_min_mps2", "accel_max_mps2") if k not in meta]
    if missing:
        raise CodegenError(f"{where}: model metadata lacks {', '.join(missing)}")
    try:
        dt_s = parse_dt_s(meta["dt_s"], f"{where}: model metadata dt_s")
    except PeriodError as exc:
        raise CodegenError(str(exc)) from None
    bounds = []
    for key in ("accel_min_mps2", "accel_max_mps2"):
        if SIGNED_DECIMAL.fullmatch(meta[key]) is None:
            raise CodegenError(f"{where}: model metadata {key} {_shown(meta[key])} is not a plain decimal")
        bounds.append(float(meta[key]))
    lo, hi = bounds
    if (lo, hi) != (C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2):
        raise CodegenError(f"{where}: bounds [{lo}, {hi}] differ from the supervisor's "
                           f"[{C.ACCEL_MIN_MPS2}, {C.ACCEL_MAX_MPS2}]")
    return dt_s, lo, hi


def generate(model_path: str | Path, config: SupervisorConfig = SupervisorConfig()) -> dict[str, str]:
    """{file name: text} of the C controller for the model file ``model_path``: the header, the
    source and their manifest (``MANIFEST``)."""
    path = Path(model_path)
    try:
        blob = path.read_bytes()
    except OSError as exc:
        raise CodegenError(f"{path}: cannot read the model: {exc}") from None
    return generate_from_bytes(blob, path.name, str(path), config)


def generate_from_bytes(blob: bytes, file_name: str, where: str,
                        config: SupervisorConfig = SupervisorConfig()) -> dict[str, str]:
    """``generate`` of a model held in memory: ``file_name`` is the name the C states (left out
    outside ``FILE_NAME``), ``where`` names it in messages."""
    import onnx

    try:
        model = onnx.load_from_string(blob)
    except Exception as exc:  # onnx's DecodeError and friends
        raise CodegenError(f"{where}: not an ONNX model: {exc}") from None
    try:
        w = ActorWeights.from_onnx(model, where)
    except WeightsError as exc:
        raise CodegenError(str(exc)) from None
    meta = model_metadata(model, where)
    check_c_metadata(meta, where)
    dt_s, lo, hi = _model_numbers(meta, where)
    consts = supervisor_constants(config)
    env_consts = envelope_constants(config.envelope, dt_s)
    params = envelope_params(config.envelope, dt_s)
    faults = list(FAULT_NAMES) + ["other"]
    reasons = [f"fault_{n}" for n in faults] + list(SUPERVISOR_REASONS) + list(ENVELOPE_C_REASONS)
    common = {
        "model_file": file_name if FILE_NAME.fullmatch(file_name) else "a file whose name is not shown here",
        "model_sha256": hashlib.sha256(blob).hexdigest(),
    }
    header = _template(HEADER + ".in").substitute(
        common,
        training_preset=meta.get("training_preset", "unknown"),
        training_seed=meta.get("training_seed", "unknown"),
        personality=meta.get("personality", "none"),
        hidden_units=w.hidden_units,
        accel_bound=f"{w.accel_bound_mps2:g}",
        dt_s=f"{dt_s:g}", dt_s_c=dt_text(dt_s) + "f",
        accel_min=f"{lo:g}", accel_max=f"{hi:g}", accel_min_c=c_macro_float(lo), accel_max_c=c_macro_float(hi),
        supervisor_comment="\n".join(f" *     {comment_text(doc, 'SupervisorConfig')}" for _, _, doc in consts),
        envelope_comment="\n".join(
            f" *     {comment_text(f'{f.name} = {getattr(config.envelope, f.name)!r}', 'EnvelopeConfig')}"
            for f in dataclasses.fields(config.envelope)),
        envelope_min=f"{config.envelope.emergency_accel_mps2:g}",
        envelope_min_c=c_macro_float(config.envelope.emergency_accel_mps2),
        envelope_default="on" if config.envelope.enabled else "off",
        history_slots=max(int(params.history_periods), 1),
        fault_enum=_enum("CF_FAULT_", faults, "CF_FAULT_COUNT"),
        reason_enum=_enum("CF_REASON_", reasons, "CF_REASON_COUNT"),
        cruise_mode_enum="\n".join(f"    {_identifier('CF_CRUISE_MODE_' + m.upper())} = {i},"
                                    for i, m in enumerate(K.MODES)),
        gap_enum="\n".join(f"    {_identifier('CF_GAP_' + g.upper())} = {i}," for i, g in enumerate(GAP_SETTINGS)),
        gap_default=_identifier("CF_GAP_" + DEFAULT_GAP.upper()),
    )
    supervisor = _template("cf_supervisor.c.in").substitute(
        zero_interventions="\n".join(f"    s->interventions[{i}] = 0u;" for i in range(len(reasons) + 1)),
        zero_cruise_modes="\n".join(f"    s->cruise_mode_steps[{i}] = 0u;" for i in range(len(K.MODES))))
    source = _template(SOURCE + ".in").substitute(
        common,
        hidden_units=w.hidden_units,
        obs_offset=", ".join(c_float(v) for v in w.obs_offset),
        obs_scale=", ".join(c_float(v) for v in w.obs_scale),
        hidden_weight=",\n".join("    {" + ", ".join(c_float(v) for v in row) + "}" for row in w.hidden_weight),
        hidden_bias=_rows(w.hidden_bias),
        out_weight=_rows(w.out_weight),
        out_bias=c_float(w.out_bias[0]),
        accel_bound_c=c_float(w.accel_bound_mps2),
        supervisor_constants="\n".join(f"#define {_identifier(m)} {v} /* {comment_text(doc, m)} */"
                                       for m, v, doc in consts),
        envelope_constants="\n".join(f"#define {_identifier(m)} {v} /* {comment_text(doc, m)} */"
                                     for m, v, doc in env_consts),
        cruise_constants="\n".join(f"#define {_identifier(m)} {v} /* {comment_text(doc, m)} */"
                                   for m, v, doc in cruise_constants()),
        reason_cases=_cases("CF_REASON_", list(zip(reasons, list(FAULT_NAMES) + [FAULT_OTHER]
                                                       + list(SUPERVISOR_REASONS) + list(ENVELOPE_C_REASONS)))),
        fault_cases=_cases("CF_FAULT_", list(zip(faults, list(FAULT_NAMES) + [FAULT_OTHER]))),
        supervisor_code=supervisor.rstrip("\n"),
    )
    return {HEADER: header, SOURCE: source, MANIFEST: manifest_text({HEADER: header, SOURCE: source})}


def manifest_text(files: dict[str, str]) -> str:
    """``sha256sum`` lines ("<hex>  <name>") of the generated files, in name order."""
    return "".join(f"{hashlib.sha256(text.encode('utf-8')).hexdigest()}  {name}\n"
                   for name, text in sorted(files.items()))


def write_sources(model_path: str | Path, out_dir: str | Path,
                  config: SupervisorConfig = SupervisorConfig()) -> list[Path]:
    """Generate and write (atomically) cf_controller.h, cf_controller.c and their manifest into
    ``out_dir`` (the manifest last: a folder whose write stopped half-way does not match it)."""
    out = Path(out_dir)
    files = generate(model_path, config)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CodegenError(f"{out}: cannot create the folder: {exc}") from None
    return [write_text_atomic(out / name, text) for name, text in files.items()]
