"""Sensor and wheel faults injected into simulated runs (off by default).

A fault is an interval ``[start, end)`` of frames on one sensor (or, on the rover, one wheel). The
kinds:

- ``dropout``: the sensor's readings are missing (NaN), in bursts at ``dropout_rate`` (the
  expected fraction of its readings missing; burst lengths uniform in ``dropout_burst_frames``,
  ``[1, 1]`` = every reading missing independently). Every maximal run of missing readings is one
  fault.
- ``spike``: for ``spike_frames`` frames each reading jumps a fraction ``spike_amplitude`` of the
  way to the bound of the sensor's range farther from it (so by at least half that fraction of the
  range, and never out of range), at ``spike_rate`` (the expected fraction of readings spiked). Spikes never fall on a missing reading or on a
  stuck / dead interval of the same sensor.
- ``stuck``: the sensor repeats its reading at ``start`` for ``stuck_duration_s``.
- ``drift``: a bias growing linearly from 0 at ``drift_rate`` (a fraction of the sensor's range per
  minute, either sign) for ``drift_duration_s``; it is gone after the interval (recalibration).
- ``dead``: from ``start`` to the end of the run the sensor reads ``dead_reading`` (``low`` / ``high``:
  the bound of its range, ``hold``: its reading at ``start``, ``missing``: NaN).
- rover only, :class:`RoverFaultConfig`: ``wheel_stuck`` (a locked wheel, dragged: its motor draws
  a stall current, the other driven wheels carry its share plus the drag, the rover slows down and
  turns towards that side for ``wheel_stuck_duration_s``) and ``wheel_broken`` (a free-rolling
  wheel from ``start`` to the end: no load current, the other driven wheels carry its share, a
  slight turn towards that side). Both change the motion and so every other sensor.

``stuck``, ``drift``, ``dead`` and the wheel kinds are events: each faulty run gets a number of them
uniform in ``events_per_run``, kinds uniform among the enabled event kinds, on distinct sensors
(distinct wheels), each starting at a uniform random frame. Dropouts and spikes hit every eligible
sensor of a faulty run. Readings changed by a fault are clipped to the sensor's range.

Which runs: ``runs`` (run ids) when given, else ``fraction * n`` (rounded half up) runs drawn from each split
in ``splits``. All fault draws come from their own random streams (derived from the corpus seed,
``seed`` and the run index), so turning faults on or off never changes the clean draws of any run,
and runs without faults keep their readings exactly.

The truth: every fault as a record ``{kind, sensor, start, end, start_time, end_time, ...}`` in the
run's ``meta["faults"]`` (frames half-open, times in s with ``end_time`` = the time of the last
frame plus one frame period, as the label segments); kind-specific values: ``value`` (stuck, dead),
``amplitude`` (spike), ``rate_per_s`` (drift, sensor units per
s), ``reading`` (dead),
``wheel``, ``turn_deg_per_m``, ``speed_factor`` (wheels; ``sensor`` is the wheel's current sensor).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from hmm2torch.corpora.core import SensorSpec

SENSOR_KINDS = ("dropout", "spike", "stuck", "drift", "dead")
WHEEL_KINDS = ("wheel_stuck", "wheel_broken")
EVENT_KINDS = ("stuck", "drift", "dead") + WHEEL_KINDS
DEAD_READINGS = ("low", "high", "hold", "missing")
SPLITS = ("train", "test")
_STREAM = 0x46415554  # "FAUT": keeps the fault streams apart from the clean ones


@dataclass
class FaultConfig:
    """Which runs get faults, which kinds, on which sensors, how often and how long (s, frames)."""

    enabled: bool = False
    seed: int = 0
    fraction: float = 0.5
    runs: list[str] = field(default_factory=list)
    splits: list[str] = field(default_factory=lambda: list(SPLITS))
    kinds: list[str] = field(default_factory=lambda: list(SENSOR_KINDS))
    sensors: list[str] = field(default_factory=list)
    events_per_run: list[int] = field(default_factory=lambda: [1, 2])
    dropout_rate: float = 0.05
    dropout_burst_frames: list[int] = field(default_factory=lambda: [1, 1])
    spike_rate: float = 0.01
    spike_frames: list[int] = field(default_factory=lambda: [1, 1])
    spike_amplitude: list[float] = field(default_factory=lambda: [0.3, 0.8])
    stuck_duration_s: list[float] = field(default_factory=lambda: [5.0, 20.0])
    drift_duration_s: list[float] = field(default_factory=lambda: [20.0, 60.0])
    drift_rate: list[float] = field(default_factory=lambda: [0.05, 0.2])
    dead_reading: str = "low"

    @classmethod
    def from_value(cls, value: Any, where: str = "faults") -> FaultConfig:
        """A config from None (the defaults: off), an instance, or a mapping (a YAML node)."""
        if value is None:
            return cls()
        if isinstance(value, cls):
            out = value
        elif isinstance(value, Mapping):
            names = {f.name for f in fields(cls)}
            unknown = sorted(set(map(str, value)) - names)
            if unknown:
                raise ValueError(f"{where}: unknown settings {unknown} (known: {sorted(names)})")
            out = cls(**{str(k): _plain(v) for k, v in value.items()})
        else:
            raise ValueError(f"{where}: expected a mapping of fault settings, got {type(value).__name__}")
        out.check(where)
        return out

    def check(self, where: str = "faults") -> None:
        """Every value in range; a ``ValueError`` naming ``where.<field>``."""
        if not isinstance(self.enabled, bool):
            raise ValueError(f"{where}.enabled: must be true or false, got {self.enabled!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"{where}.seed: must be an integer >= 0, got {self.seed!r}")
        for name in ("runs", "splits", "kinds", "sensors") + (
            ("wheels",) if isinstance(self, RoverFaultConfig) else ()
        ):
            value = getattr(self, name)
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise ValueError(f"{where}.{name}: expected a list of names, got {value!r}")
        allowed = SENSOR_KINDS + (WHEEL_KINDS if isinstance(self, RoverFaultConfig) else ())
        bad = [k for k in self.kinds if k not in allowed]
        if bad:
            raise ValueError(f"{where}.kinds: unknown kinds {bad} (known: {list(allowed)})")
        for name in ("fraction", "dropout_rate", "spike_rate") + (
            ("wheel_stuck_drag",) if isinstance(self, RoverFaultConfig) else ()
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{where}.{name}: expected a number, got {value!r}")
        if not 0.0 <= self.fraction <= 1.0:
            raise ValueError(f"{where}.fraction: must be in [0, 1], got {self.fraction}")
        bad = [s for s in self.splits if s not in SPLITS]
        if bad:
            raise ValueError(f"{where}.splits: unknown splits {bad} (known: {list(SPLITS)})")
        for name in ("dropout_rate", "spike_rate"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{where}.{name}: must be in [0, 1), got {getattr(self, name)}")
        if self.dead_reading not in DEAD_READINGS:
            raise ValueError(f"{where}.dead_reading: must be one of {list(DEAD_READINGS)}, got {self.dead_reading!r}")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name.endswith(("_frames", "_per_run")):
                _check_range(value, f"{where}.{f.name}", integer=True, low=0 if f.name == "events_per_run" else 1)
            elif f.name.endswith(("_s", "_rate", "_amplitude", "_speed", "_current", "_per_m")) and isinstance(
                value, list
            ):
                _check_range(value, f"{where}.{f.name}", integer=False, low=0.0)
        if self.spike_amplitude[1] > 1.0:
            raise ValueError(f"{where}.spike_amplitude: a fraction of the way to the range bound, <= 1")


@dataclass
class RoverFaultConfig(FaultConfig):
    """Rover faults: the sensor faults plus stuck and broken wheels (``wheels``: the eligible wheels,
    empty = every driven one)."""

    kinds: list[str] = field(default_factory=lambda: list(SENSOR_KINDS + WHEEL_KINDS))
    wheels: list[str] = field(default_factory=list)
    wheel_stuck_duration_s: list[float] = field(default_factory=lambda: [10.0, 40.0])
    wheel_stuck_turn_deg_per_m: list[float] = field(default_factory=lambda: [4.0, 12.0])
    wheel_stuck_speed: list[float] = field(default_factory=lambda: [0.6, 0.85])
    wheel_stuck_current: list[float] = field(default_factory=lambda: [4.0, 6.0])
    wheel_stuck_drag: float = 1.0
    wheel_broken_turn_deg_per_m: list[float] = field(default_factory=lambda: [1.0, 4.0])
    wheel_broken_speed: list[float] = field(default_factory=lambda: [0.85, 1.0])

    def check(self, where: str = "faults") -> None:
        super().check(where)
        for name in ("wheel_stuck_speed", "wheel_broken_speed"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi <= 1.0:
                raise ValueError(f"{where}.{name}: must satisfy 0 < low <= high <= 1, got {[lo, hi]}")
        if not self.wheel_stuck_drag >= 0:
            raise ValueError(f"{where}.wheel_stuck_drag: must be >= 0, got {self.wheel_stuck_drag}")


def _plain(value: Any) -> Any:
    """YAML containers (e.g. OmegaConf lists) -> plain lists."""
    if isinstance(value, Sequence) and not isinstance(value, str):
        return [_plain(v) for v in value]
    return value


def _check_range(value: Any, where: str, integer: bool, low: float) -> None:
    if not isinstance(value, list) or len(value) != 2:
        raise ValueError(f"{where}: expected [low, high], got {value!r}")
    kinds = (int,) if integer else (int, float)
    if any(isinstance(v, bool) or not isinstance(v, kinds) for v in value):
        raise ValueError(f"{where}: expected two {'integers' if integer else 'numbers'}, got {value!r}")
    if not low <= value[0] <= value[1]:
        raise ValueError(f"{where}: must satisfy {low} <= low <= high, got {value!r}")


def faults_record(cfg: FaultConfig) -> dict[str, Any]:
    """The settings as written into the corpus generator entry."""
    return asdict(cfg)


def check_targets(cfg: FaultConfig, sensor_names: list[str], wheel_names: list[str] = ()) -> None:
    """``cfg.sensors`` (and ``cfg.wheels``) name sensors (wheels) of the simulator."""
    bad = [s for s in cfg.sensors if s not in sensor_names]
    if bad:
        raise ValueError(f"faults.sensors: unknown sensors {bad} (known: {sensor_names})")
    bad = [w for w in getattr(cfg, "wheels", []) if w not in wheel_names]
    if bad:
        raise ValueError(f"faults.wheels: {bad} are not driven wheels (driven: {list(wheel_names)})")


# ----------------------------------------------------------------------------- which runs
def select_faulty_runs(cfg: FaultConfig, seed: int, splits: dict[str, list[str]]) -> set[str]:
    """Run ids that get faults: ``cfg.runs`` if given (each must exist), else ``fraction * n``
    runs of each split in ``cfg.splits``, drawn from a stream of their own."""
    every = [r for ids in splits.values() for r in ids]
    unknown = sorted(set(cfg.runs) - set(every))
    if unknown:
        raise ValueError(f"faults.runs: unknown run ids {unknown[:5]} (the corpus has {every[:3]}...)")
    if not cfg.enabled:
        return set()
    if cfg.runs:
        return set(cfg.runs)
    rng = np.random.default_rng([int(seed), _STREAM, int(cfg.seed)])
    chosen: set[str] = set()
    for split in SPLITS:
        ids = splits.get(split, [])
        k = int(cfg.fraction * len(ids) + 0.5)  # rounded half up
        picks = rng.permutation(len(ids))[:k]  # drawn for every split, so one split's choice keeps
        if split in cfg.splits:  # its runs when another split is left out
            chosen.update(ids[i] for i in picks)
    return chosen


def fault_rng(seed: int, index: int, cfg: FaultConfig, part: int = 0) -> np.random.Generator:
    """The fault stream ``part`` of run ``index`` (independent of the run's clean stream; part 0
    draws the faults, others the noise of what a fault does)."""
    return np.random.default_rng([int(seed), int(index), _STREAM, int(cfg.seed), int(part)])


# ----------------------------------------------------------------------------- drawing
@dataclass
class Fault:
    """One drawn fault on sensor column ``sensor`` (or a wheel), frames ``[start, end)``."""

    kind: str
    sensor: str
    start: int
    end: int
    params: dict[str, Any] = field(default_factory=dict)


def _bursts(rng: np.random.Generator, n_frames: int, rate: float, lengths: list[int]) -> list[tuple[int, int]]:
    """Bursts in ``[0, n_frames)``: geometric gaps (mean so that the expected covered fraction is
    ``rate``) and lengths uniform in ``lengths``; with lengths [1, 1] every frame is covered
    independently with probability ``rate``."""
    if rate <= 0 or n_frames == 0:
        return []
    mean_len = 0.5 * (lengths[0] + lengths[1])
    p_gap_end = 1.0 / (mean_len * (1.0 - rate) / rate + 1.0)  # gap ~ geometric on {0, 1, ...}
    out, t = [], int(rng.geometric(p_gap_end)) - 1
    while t < n_frames:
        length = int(rng.integers(lengths[0], lengths[1] + 1))
        out.append((t, min(n_frames, t + length)))
        t += length + int(rng.geometric(p_gap_end)) - 1
    return out


def _merge(intervals: list[tuple[int, int]]) -> list[tuple[int, int]]:
    merged: list[list[int]] = []
    for a, b in intervals:
        if merged and a <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], b)
        else:
            merged.append([a, b])
    return [(a, b) for a, b in merged]


def _frames(rng: np.random.Generator, seconds: list[float], frame_period: float) -> int:
    return max(1, int(round(rng.uniform(*seconds) / frame_period)))


def draw_faults(
    cfg: FaultConfig,
    rng: np.random.Generator,
    n_frames: int,
    frame_period: float,
    sensors: list[SensorSpec],
    wheels: Mapping[str, str] | None = None,
) -> list[Fault]:
    """Every fault of one faulty run (events first, then dropouts and spikes per eligible sensor).

    ``wheels``: the wheels a wheel fault may hit -> the name of the sensor measuring that wheel's
    motor current (the sensor its faults are recorded under).
    """
    wheels = dict(wheels or {})
    names = [s.name for s in sensors]
    eligible = list(cfg.sensors) or names
    events: list[Fault] = []
    event_kinds = [k for k in cfg.kinds if k in EVENT_KINDS and (k not in WHEEL_KINDS or wheels)]
    if n_frames == 0:
        return []
    if event_kinds:
        n_events = int(rng.integers(cfg.events_per_run[0], cfg.events_per_run[1] + 1))
        free_sensors, free_wheels = list(eligible), sorted(wheels)
        for _ in range(n_events):
            kind = event_kinds[int(rng.integers(len(event_kinds)))]
            pool = free_wheels if kind in WHEEL_KINDS else free_sensors
            if not pool:
                continue
            target = pool.pop(int(rng.integers(len(pool))))
            start = int(rng.integers(n_frames))
            params: dict[str, Any] = {"wheel": target} if kind in WHEEL_KINDS else {}
            if kind == "stuck":
                end = min(n_frames, start + _frames(rng, cfg.stuck_duration_s, frame_period))
            elif kind == "drift":
                end = min(n_frames, start + _frames(rng, cfg.drift_duration_s, frame_period))
                params["rate"] = float(rng.uniform(*cfg.drift_rate)) * (1.0 if rng.random() < 0.5 else -1.0)
            elif kind == "dead":
                end = n_frames
                params["reading"] = cfg.dead_reading
            else:
                if not isinstance(cfg, RoverFaultConfig):
                    raise ValueError(f"faults.kinds: {kind!r} needs the rover's fault settings (RoverFaultConfig)")
                if kind == "wheel_stuck":
                    end = min(n_frames, start + _frames(rng, cfg.wheel_stuck_duration_s, frame_period))
                    params["turn_deg_per_m"] = float(rng.uniform(*cfg.wheel_stuck_turn_deg_per_m))
                    params["speed_factor"] = float(rng.uniform(*cfg.wheel_stuck_speed))
                    params["current"] = float(rng.uniform(*cfg.wheel_stuck_current))
                else:
                    end = n_frames
                    params["turn_deg_per_m"] = float(rng.uniform(*cfg.wheel_broken_turn_deg_per_m))
                    params["speed_factor"] = float(rng.uniform(*cfg.wheel_broken_speed))
            events.append(Fault(kind, wheels[target] if kind in WHEEL_KINDS else target, start, end, params))
    out = list(events)
    for name in eligible:
        missing = (
            _merge(_bursts(rng, n_frames, cfg.dropout_rate, cfg.dropout_burst_frames)) if "dropout" in cfg.kinds else []
        )
        out.extend(Fault("dropout", name, a, b) for a, b in missing)
        if "spike" not in cfg.kinds:
            continue
        blocked = np.zeros(n_frames, dtype=bool)
        for a, b in missing:
            blocked[a:b] = True
        for f in events:
            if f.sensor == name and f.kind in ("stuck", "dead"):
                blocked[f.start : f.end] = True
        for a, b in _bursts(rng, n_frames, cfg.spike_rate, cfg.spike_frames):
            amplitude = float(rng.uniform(*cfg.spike_amplitude))
            if not blocked[a:b].any():
                out.append(Fault("spike", name, a, b, {"amplitude": amplitude}))
    return out


# ----------------------------------------------------------------------------- applying
def apply_sensor_faults(
    frames: np.ndarray, time: np.ndarray, frame_period: float, sensors: list[SensorSpec], faults: list[Fault]
) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """Frames (T, D) with the sensor faults applied (a copy) and the truth records of every fault
    (wheel faults included; events first, then dropouts and spikes by sensor and start)."""
    out = np.array(frames, dtype=np.float64, copy=True)
    names = [s.name for s in sensors]
    records: list[dict[str, Any]] = []

    def span(j: int) -> float:
        spec = sensors[j]
        if spec.low is None or spec.high is None:
            finite = out[:, j][np.isfinite(out[:, j])]
            return float(np.ptp(finite)) if finite.size else 1.0
        return float(spec.high - spec.low)

    def clip(j: int, a: int, b: int) -> None:
        spec = sensors[j]
        lo = -np.inf if spec.low is None else spec.low
        hi = np.inf if spec.high is None else spec.high
        out[a:b, j] = np.clip(out[a:b, j], lo, hi)

    order = {"stuck": 0, "dead": 0, "drift": 1, "wheel_stuck": 1, "wheel_broken": 1, "spike": 2, "dropout": 3}
    for f in sorted(faults, key=lambda f: order[f.kind]):  # stable: drawing order within a kind
        extra: dict[str, Any] = {}
        j = names.index(f.sensor)
        if f.kind == "stuck":
            value = float(out[f.start, j])
            out[f.start : f.end, j] = value
            extra["value"] = round(value, 6)
        elif f.kind == "dead":
            reading = f.params["reading"]
            value = {
                "low": sensors[j].low,
                "high": sensors[j].high,
                "hold": float(out[f.start, j]),
                "missing": float("nan"),
            }[reading]
            if value is None:
                raise ValueError(f"faults.dead_reading: {reading!r} needs a {reading} bound on sensor {f.sensor!r}")
            out[f.start :, j] = value
            extra["reading"] = reading
            if reading != "missing":
                extra["value"] = round(float(value), 6)
        elif f.kind == "drift":
            rate_per_s = f.params["rate"] * span(j) / 60.0
            out[f.start : f.end, j] += rate_per_s * (time[f.start : f.end] - time[f.start])
            clip(j, f.start, f.end)
            extra["rate_per_s"] = round(rate_per_s, 6)
        elif f.kind == "spike":
            spec, now = sensors[j], out[f.start : f.end, j]
            if spec.low is not None and spec.high is not None:  # per frame, the farther bound
                bound = np.where(now < 0.5 * (spec.low + spec.high), spec.high, spec.low)
            else:  # unbounded: one span of the run's readings up (down) from a low (high) reading
                up = now[0] < float(np.nanmedian(out[:, j]))
                bound = now[0] + (span(j) if up else -span(j))
            out[f.start : f.end, j] = now + f.params["amplitude"] * (bound - now)
            extra["amplitude"] = round(f.params["amplitude"], 6)
        elif f.kind == "dropout":
            out[f.start : f.end, j] = np.nan
        else:  # wheel faults act on the motion; recorded here
            extra = {k: round(v, 6) if isinstance(v, float) else v for k, v in f.params.items()}
        records.append(fault_record(f, time, frame_period, extra))
    records.sort(key=lambda r: (order[r["kind"]] // 2, r["sensor"], r["start"]))
    return out, records


def fault_record(f: Fault, time: np.ndarray, frame_period: float, extra: dict[str, Any]) -> dict[str, Any]:
    """The truth record of one fault: kind, sensor, frames ``[start, end)`` and their times."""
    return {
        "kind": f.kind,
        "sensor": f.sensor,
        "start": int(f.start),
        "end": int(f.end),
        "start_time": round(float(time[f.start]), 6),
        "end_time": round(float(time[f.end - 1]) + frame_period, 6),
        **extra,
    }
