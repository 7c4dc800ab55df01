"""Feature pipelines: sensor selection, per-side selection, derivatives, normalisation, resampling.

A :class:`FeaturePipeline` is an ``nn.Module``: ``bind(sensors)`` resolves names/angles to column
indices, ``fit(xs)`` estimates normalisation on training sequences, ``forward(x)`` maps
``(T, D)`` or ``(B, T, D)`` to features in pure torch ops (so it can be scripted), and
``state_dict()`` carries both the fitted buffers and the pipeline's configuration (extra
state), so it can be stored with a model. Resampling to constant travelled distance changes the
frame clock and the labels, so it acts on whole runs (:meth:`FeaturePipeline.prepare_run`).

Missing readings (NaN) propagate and do not spread: by default a derived value is missing exactly
when an input it uses is missing (a derivative's frames with nonzero weight, a running minimum's
window). With ``min_present`` set, a windowed feature (:class:`RollingMin`, :class:`Derivative`)
is computed over the readings of its window that are present, and is missing only when fewer
than ``min_present`` of them are; a window with every reading present gives the default's value
bit for bit. Normalisation statistics are taken over the readings present. inf is never a
missing reading: ``fit`` and ``transform_run`` refuse it naming the sequence, frame and column.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from hmm2torch.corpora.core import Run, SensorSpec, segments_from_frame_labels, side_sensor_indices

__all__ = [
    "FeatureStep",
    "SelectSensors",
    "SideSelect",
    "Derivative",
    "RollingMin",
    "Normalize",
    "FeaturePipeline",
    "side_sensor_indices",
    "resample_run_by_distance",
]


def _check_min_present(min_present: Any, low: int, window: int) -> int:
    """``min_present`` of a windowed step: None (returned as 0, the default rule) or an integer in
    [low, window]; a ``ValueError`` naming it otherwise."""
    if min_present is None:
        return 0
    if not isinstance(min_present, (int, np.integer)) or isinstance(min_present, bool):
        raise ValueError(f"min_present: expected None or an integer in [{low}, {window}], got {min_present!r}")
    if not low <= int(min_present) <= window:
        raise ValueError(
            f"min_present: expected None or an integer in [{low}, {window}] (the window), got {min_present}"
        )
    return int(min_present)


def _lagged(x: Tensor, lag: int) -> Tensor:
    """``x`` delayed by ``lag`` frames along dim -2, the first frame standing in for the frames
    before the start: out[t] = x[max(t - lag, 0)]. (.., T, D) -> (.., T, D)."""
    n = x.shape[-2]
    if lag == 0:
        return x
    first = x.narrow(-2, 0, 1)
    if lag < n:
        return torch.cat([first.expand_as(x.narrow(-2, 0, lag)), x.narrow(-2, 0, n - lag)], dim=-2)
    return first.expand_as(x)


class FeatureStep(nn.Module):
    """Base class: ``bind`` (input names -> output names), ``fit`` (optional), ``forward``."""

    def bind(self, names: list[str], sensors: list[SensorSpec] | None) -> list[str]:
        return list(names)

    def fit(self, xs: list[Tensor]) -> None:  # noqa: B027 - optional hook
        pass

    def config(self) -> dict[str, Any]:
        raise NotImplementedError


class _IndexStep(FeatureStep):
    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("index", torch.zeros(0, dtype=torch.long))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # resize to the stored shape
        key = prefix + "index"
        if key in state_dict:
            self.index = torch.empty_like(state_dict[key])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, x: Tensor) -> Tensor:
        return x.index_select(-1, self.index)


class SelectSensors(_IndexStep):
    """Keep columns given by name or index, in the given order. (.., T, D) -> (.., T, len(columns))."""

    def __init__(self, columns: Sequence[str | int]) -> None:
        super().__init__()
        if len(columns) == 0:
            raise ValueError("columns: must name at least one sensor")
        self.columns = list(columns)

    def bind(self, names, sensors):
        idx = []
        for c in self.columns:
            if isinstance(c, (int, np.integer)) and not isinstance(c, bool):
                if not -len(names) <= c < len(names):
                    raise ValueError(f"columns: index {c} out of range for {len(names)} inputs")
                idx.append(int(c) % len(names))
            elif isinstance(c, str):
                if c not in names:
                    raise ValueError(f"columns: no input named {c!r} (inputs {names})")
                idx.append(names.index(c))
            else:
                raise ValueError(f"columns: {c!r} is neither a name nor an index")
        self.index = torch.tensor(idx, dtype=torch.long)
        return [names[i] for i in idx]

    def config(self):
        return {"type": "SelectSensors", "columns": self.columns}


class SideSelect(_IndexStep):
    """The paper's per-side selection: the sensor perpendicular to a wall and its neighbours
    (needs ``angle_deg`` on the sensors; must be the first step). Output ordered front to back."""

    def __init__(self, side: str, neighbours: int = 1) -> None:
        super().__init__()
        if side not in ("left", "right"):
            raise ValueError(f"side: must be 'left' or 'right', got {side!r}")
        self.side, self.neighbours = side, int(neighbours)

    def bind(self, names, sensors):
        if sensors is None or [s.name for s in sensors] != list(names):
            raise ValueError("SideSelect: must be the first step and needs the sensor specs (with angle_deg)")
        idx = side_sensor_indices(sensors, self.side, self.neighbours)
        self.index = torch.tensor(idx, dtype=torch.long)
        return [names[i] for i in idx]

    def config(self):
        return {"type": "SideSelect", "side": self.side, "neighbours": self.neighbours}


class Derivative(FeatureStep):
    """Causal rate of change per frame: the least-squares slope of x over the last ``window``
    frames, d[t] = sum_k w_k x[t - window + 1 + k] (the first frame stands in for frames before
    the start). ``window=2`` is the first difference d[t] = x[t] - x[t-1], d[0] = 0; a longer
    window averages the frame noise out of the slope (HTK-style regression deltas, delayed to stay
    causal: the slope of frame t is centred ``(window - 1) / 2`` frames back). With ``keep=True``
    the output is [x, d] (2 D columns). (.., T, D) -> (.., T, D or 2 D).

    Missing readings: with ``min_present=None`` (default) a slope is missing (NaN) when a frame
    it weighs is (the centre frame of an odd window has weight 0 and is not used). With
    ``min_present=k`` (2 <= k <= window) a window that misses a weighed frame gets the
    least-squares slope of its present readings against their frame positions, and is missing
    only when fewer than k of its ``window`` readings are present (the first frame's reading
    counts once for each frame before the start it stands in for). A window with at least k
    readings present and every weighed frame among them gives the default's value bit for bit
    (so does a fully observed input)."""

    def __init__(self, keep: bool = False, window: int = 2, min_present: int | None = None) -> None:
        super().__init__()
        if not isinstance(window, int) or isinstance(window, bool) or window < 2:
            raise ValueError(f"window: expected an integer >= 2, got {window!r}")
        self.keep = bool(keep)
        self.window = window
        self.present_needed: int = _check_min_present(min_present, 2, window)
        centre = (window - 1) / 2
        spread = sum((k - centre) ** 2 for k in range(window))
        self.lag_weights = [(window - 1 - lag - centre) / spread for lag in range(window)]

    def bind(self, names, sensors):
        d = [f"d_{n}" for n in names]
        return [*names, *d] if self.keep else d

    def forward(self, x: Tensor) -> Tensor:
        n = x.shape[-2]
        d = torch.zeros_like(x)
        if n > 1:
            first = x.narrow(-2, 0, 1)
            for lag in range(self.window):
                if self.lag_weights[lag] == 0:  # unused: a missing reading there stays out
                    continue
                if lag == 0:
                    shifted = x
                elif lag < n:
                    shifted = torch.cat([first.expand_as(x.narrow(-2, 0, lag)), x.narrow(-2, 0, n - lag)], dim=-2)
                else:
                    shifted = first.expand_as(x)
                d = d + self.lag_weights[lag] * shifted
            if self.present_needed > 0:
                slope, enough = self._slope_of_present(x)
                d = torch.where(enough, torch.where(torch.isnan(d), slope, d), torch.full_like(d, float("nan")))
        return torch.cat([x, d], dim=-1) if self.keep else d

    def _slope_of_present(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Per cell (.., T, D): the least-squares slope of the window's present readings against
        their positions, and whether at least ``present_needed`` readings are present (bool)."""
        missing = torch.isnan(x)
        present = (~missing).to(x.dtype)
        filled = torch.where(missing, torch.zeros_like(x), x)
        count = torch.zeros_like(x)
        position_sum = torch.zeros_like(x)
        for lag in range(self.window):
            m = _lagged(present, lag)
            count = count + m
            position_sum = position_sum + float(self.window - 1 - lag) * m
        mean_position = position_sum / count.clamp_min(1.0)
        slope_sum = torch.zeros_like(x)
        spread = torch.zeros_like(x)
        for lag in range(self.window):
            offset = (float(self.window - 1 - lag) - mean_position) * _lagged(present, lag)
            slope_sum = slope_sum + offset * _lagged(filled, lag)
            spread = spread + offset * offset
        enough = (count >= float(self.present_needed)) & (spread > 0)
        return slope_sum / torch.where(enough, spread, torch.ones_like(spread)), enough

    def config(self):
        cfg: dict[str, Any] = {"type": "Derivative", "keep": self.keep, "window": self.window}
        if self.present_needed > 0:  # left out by default: stored configs keep their bytes
            cfg["min_present"] = self.present_needed
        return cfg


class RollingMin(FeatureStep):
    """Causal running minimum over ``window`` frames: y[t] = min(x[t - window + 1 .. t]) (the
    first frames use the frames there are). For range sensors a missed echo reads the maximum
    range for single frames; the nearest echo of the last few frames removes those dropouts
    while a real opening, lasting many frames, stays (it starts ``window - 1`` frames later).

    Missing readings: with ``min_present=None`` (default) a minimum is missing (NaN) when a
    reading of its window is. With ``min_present=k`` (1 <= k <= window) it is the minimum of the
    window's present readings, missing only when fewer than k of its ``window`` readings are
    present (the first frame's reading counts once for each frame before the start it stands
    in for); ``k=1``: missing only when every reading of the window is. A window with every
    reading present gives the default's value bit for bit.

    ``reach=r`` (``window <= r``, needs ``min_present``) lets a window with missing readings
    reach further back: y[t] is the minimum of the last ``window`` readings present among the
    ``r`` frames x[t - r + 1 .. t], missing when fewer than k of those ``r`` frames' readings are
    present. A minimum over fewer readings removes fewer missed echoes; reaching back keeps it
    over ``window`` readings where the last ``r`` frames hold them (its delay grows by the
    missing frames it steps over). ``reach=None`` (default) is ``reach=window``, the rule above;
    with every reading present any ``reach`` gives the default's value bit for bit."""

    def __init__(self, window: int = 3, min_present: int | None = None, reach: int | None = None) -> None:
        super().__init__()
        if not isinstance(window, int) or isinstance(window, bool) or window < 1:
            raise ValueError(f"window: expected a positive integer, got {window!r}")
        self.window = window
        self.present_needed: int = _check_min_present(min_present, 1, window)
        if reach is not None and (not isinstance(reach, (int, np.integer)) or isinstance(reach, bool)):
            raise ValueError(f"reach: expected None or an integer >= window ({window}), got {reach!r}")
        if reach is not None and int(reach) < window:
            raise ValueError(f"reach: expected None or an integer >= window ({window}), got {reach}")
        if reach is not None and self.present_needed == 0:
            raise ValueError("reach: needs min_present (the minimum over the readings present)")
        self.reach: int = window if reach is None else int(reach)

    def forward(self, x: Tensor) -> Tensor:
        if self.reach > self.window:
            return self._min_reaching_back(x)
        if self.present_needed > 0:
            return self._min_of_present(x)
        return self._min(x)

    def _min_reaching_back(self, x: Tensor) -> Tensor:
        """The minimum of the last ``window`` present readings among the last ``reach`` frames;
        NaN where fewer than ``present_needed`` are present. (.., T, D) -> (.., T, D)."""
        y = torch.full_like(x, float("inf"))
        taken = torch.zeros(x.shape, dtype=torch.int32, device=x.device)
        for lag in range(self.reach):
            lagged = _lagged(x, lag)
            take = (~torch.isnan(lagged)) & (taken < self.window)
            y = torch.where(take, torch.minimum(y, lagged), y)
            taken = taken + take.to(torch.int32)
        return torch.where(taken >= self.present_needed, y, torch.full_like(y, float("nan")))

    def _min_of_present(self, x: Tensor) -> Tensor:
        """The minimum over the window's present readings; NaN where fewer than
        ``present_needed`` are present. (.., T, D) -> (.., T, D)."""
        missing = torch.isnan(x)
        y = self._min(torch.where(missing, torch.full_like(x, float("inf")), x))
        present = (~missing).to(torch.int32)
        count = present
        for lag in range(1, self.window):
            count = count + _lagged(present, lag)
        return torch.where(count >= self.present_needed, y, torch.full_like(y, float("nan")))

    def _min(self, x: Tensor) -> Tensor:
        y = x
        n = x.shape[-2]
        for k in range(1, min(self.window, n)):
            first = x.narrow(-2, 0, 1).expand_as(x.narrow(-2, 0, k))
            y = torch.minimum(y, torch.cat([first, x.narrow(-2, 0, n - k)], dim=-2))
        return y

    def config(self):
        cfg: dict[str, Any] = {"type": "RollingMin", "window": self.window}
        if self.present_needed > 0:  # left out by default: stored configs keep their bytes
            cfg["min_present"] = self.present_needed
        if self.reach > self.window:
            cfg["reach"] = self.reach
        return cfg


def check_normalize_buffers(mean: Any, std: Any, prefix: str = "") -> None:
    """Stored ``mean`` and ``std`` of a :class:`Normalize`: float tensors (F,) of equal length,
    finite, ``std > 0``; a ``ValueError`` naming the buffer otherwise."""
    for name, t in (("mean", mean), ("std", std)):
        if not isinstance(t, Tensor) or not t.is_floating_point():
            got = f"a {t.dtype} tensor" if isinstance(t, Tensor) else type(t).__name__
            raise ValueError(f"{prefix}{name}: expected a float tensor (F,), got {got}")
        if t.dim() != 1:
            raise ValueError(f"{prefix}{name}: expected shape (F,), got {tuple(t.shape)}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{prefix}{name}: holds a value that is not finite")
    if mean.shape != std.shape:
        raise ValueError(f"{prefix}mean / std: lengths {mean.shape[0]} and {std.shape[0]} differ")
    if bool((std <= 0).any()):
        raise ValueError(f"{prefix}std: must be > 0")


class Normalize(FeatureStep):
    """(x - mean) / std per column, fitted on training sequences (std floored at ``eps``)."""

    def __init__(self, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = float(eps)
        self.register_buffer("mean", torch.zeros(0))
        self.register_buffer("std", torch.ones(0))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        mean, std = state_dict.get(prefix + "mean"), state_dict.get(prefix + "std")
        if mean is not None or std is not None:
            check_normalize_buffers(mean, std, prefix)
            self.mean, self.std = torch.empty_like(mean), torch.empty_like(std)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def fit(self, xs: list[Tensor]) -> None:
        """Mean and std per column over the readings present (NaN: missing) of ``xs``."""
        if not xs:
            raise ValueError("Normalize.fit: no training sequences")
        cat = torch.cat([x.reshape(-1, x.shape[-1]) for x in xs], dim=0).double()
        present = ~torch.isnan(cat)
        if bool(present.all()):
            self.mean = cat.mean(0).float()
            self.std = cat.std(0, unbiased=False).clamp_min(self.eps).float()
            return
        count = present.sum(0)
        if bool((count == 0).any()):
            raise ValueError(f"Normalize.fit: column {int((count == 0).nonzero()[0])} has no reading (all missing)")
        zero = torch.zeros_like(cat)
        mean = torch.where(present, cat, zero).sum(0) / count
        dev = torch.where(present, cat - mean, zero)
        self.mean = mean.float()
        self.std = ((dev * dev).sum(0) / count).sqrt().clamp_min(self.eps).float()

    def forward(self, x: Tensor) -> Tensor:
        if self.mean.numel() != x.shape[-1]:
            raise RuntimeError("Normalize: not fitted for this input width")
        return (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)

    def config(self):
        return {"type": "Normalize", "eps": self.eps}


_STEP_TYPES = {
    "SelectSensors": SelectSensors,
    "SideSelect": SideSelect,
    "Derivative": Derivative,
    "RollingMin": RollingMin,
    "Normalize": Normalize,
}


def resample_run_by_distance(run: Run, step: float, distance_column: str = "distance") -> Run:
    """Resample a run onto a constant travelled-distance grid (``step`` in the column's unit).

    Sensors, time and aux columns are interpolated linearly; labels take the label of the
    nearest original frame. Frames where the distance does not increase are merged.
    """
    if not step > 0:
        raise ValueError(f"step: must be > 0, got {step}")
    dist = run.column(distance_column)
    keep = np.concatenate([[True], np.diff(dist) > 0])
    d = dist[keep]
    grid = np.arange(d[0], d[-1] + 1e-9, step)

    def interp(col: np.ndarray) -> np.ndarray:
        return np.interp(grid, d, col[keep])

    frames = (
        np.column_stack([interp(run.frames[:, j]) for j in range(run.frames.shape[1])])
        if run.frames.shape[1]
        else np.zeros((len(grid), 0))
    )
    right = np.clip(np.searchsorted(d, grid), 1, len(d) - 1) if len(d) > 1 else np.zeros(len(grid), dtype=int)
    left = np.maximum(right - 1, 0)
    nearest = np.where(np.abs(d[left] - grid) <= np.abs(d[right] - grid), left, right)
    src = np.flatnonzero(keep)[nearest]
    tracks = {name: segments_from_frame_labels(run.frame_labels(name)[src]) for name in run.tracks}
    return Run(
        run_id=run.run_id,
        frames=frames,
        time=interp(run.time),
        sensors=list(run.sensors),
        tracks=tracks,
        aux={k: interp(v) for k, v in run.aux.items()},
        aux_units=dict(run.aux_units),
        meta={**run.meta, "resampled_step": step},
    )


def _refuse_inf(x: Tensor, where: str) -> None:
    """inf is never a missing reading: a ``ValueError`` naming the frame and column of the first."""
    if x.is_floating_point() and bool(torch.isinf(x).any()):
        frame, column = torch.isinf(x.reshape(-1, x.shape[-1])).nonzero()[0].tolist()
        raise ValueError(f"{where}: inf at frame {frame}, column {column} (only NaN marks a missing reading)")


class FeaturePipeline(nn.Module):
    """A sequence of feature steps (optionally after resampling runs to constant distance).

    steps: FeatureStep modules (or config dicts with a 'type' key); resample_step: frame spacing
    in the distance column's unit, or None to keep the recorded clock.
    """

    def __init__(
        self,
        steps: Sequence[FeatureStep | dict] = (),
        resample_step: float | None = None,
        distance_column: str = "distance",
    ) -> None:
        super().__init__()
        built = []
        for i, s in enumerate(steps):
            if isinstance(s, dict):
                s = dict(s)
                kind = s.pop("type", None)
                if kind not in _STEP_TYPES:
                    raise ValueError(f"steps[{i}]: unknown step type {kind!r} (known {sorted(_STEP_TYPES)})")
                s = _STEP_TYPES[kind](**s)
            if not isinstance(s, FeatureStep):
                raise ValueError(f"steps[{i}]: {s!r} is not a FeatureStep")
            built.append(s)
        self.steps = nn.ModuleList(built)
        if resample_step is not None and not resample_step > 0:
            raise ValueError(f"resample_step: must be > 0 or None, got {resample_step}")
        self.resample_step = resample_step
        self.distance_column = distance_column
        self.input_names: list[str] = []
        self.output_names: list[str] = []

    def bind(self, sensors: Sequence[SensorSpec] | Sequence[str]) -> list[str]:
        """Resolve columns against the input sensors; returns the output feature names."""
        specs = [s for s in sensors if isinstance(s, SensorSpec)]
        names = [s.name if isinstance(s, SensorSpec) else str(s) for s in sensors]
        self.input_names = list(names)
        cur: list[str] = list(names)
        for i, step in enumerate(self.steps):
            cur = step.bind(cur, specs if (i == 0 and len(specs) == len(names)) else None)
        self.output_names = cur
        return cur

    def prepare_run(self, run: Run) -> Run:
        """Run-level steps (resampling); identity when ``resample_step`` is None."""
        if self.resample_step is None:
            return run
        return resample_run_by_distance(run, self.resample_step, self.distance_column)

    def fit(self, data: Sequence[Run] | Sequence[Tensor]) -> "FeaturePipeline":
        """Bind (for runs) and fit every step in order on training sequences (T, D)."""
        if not data:
            raise ValueError("fit: no training data")
        if isinstance(data[0], Run):
            self.bind(data[0].sensors)
            xs = [torch.as_tensor(self.prepare_run(r).frames, dtype=torch.float32) for r in data]
        else:
            xs = [torch.as_tensor(x, dtype=torch.float32) for x in data]
        if not self.input_names:
            self.bind([f"x{i}" for i in range(xs[0].shape[-1])])
        for i, x in enumerate(xs):
            _refuse_inf(x, f"data[{i}]")
        for step in self.steps:
            step.fit(xs)
            xs = [step(x) for x in xs]
        return self

    def forward(self, x: Tensor) -> Tensor:
        """(.., T, D_in) -> (.., T, D_out)."""
        for step in self.steps:
            x = step(x)
        return x

    def transform_run(self, run: Run) -> tuple[Tensor, Run]:
        """Features (T', D_out) float32 of a run, and the (possibly resampled) run they belong to."""
        if self.input_names and run.sensor_names != self.input_names:
            raise ValueError(f"run {run.run_id!r}: sensors {run.sensor_names} differ from the bound {self.input_names}")
        if not self.input_names:
            self.bind(run.sensors)
        prepared = self.prepare_run(run)
        _refuse_inf(torch.as_tensor(prepared.frames), f"run {run.run_id!r}")
        with torch.no_grad():
            return self(torch.as_tensor(prepared.frames, dtype=torch.float32)), prepared

    def config(self) -> dict[str, Any]:
        return {
            "steps": [s.config() for s in self.steps],
            "resample_step": self.resample_step,
            "distance_column": self.distance_column,
            "input_names": self.input_names,
            "output_names": self.output_names,
        }

    def get_extra_state(self) -> dict[str, Any]:
        return self.config()

    def set_extra_state(self, state: dict[str, Any]) -> None:
        self.input_names = list(state.get("input_names", []))
        self.output_names = list(state.get("output_names", []))

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> "FeaturePipeline":
        """Rebuild a fitted pipeline from ``state_dict()`` alone."""
        cfg = state["_extra_state"]
        pipe = cls(steps=cfg["steps"], resample_step=cfg["resample_step"], distance_column=cfg["distance_column"])
        pipe.load_state_dict(state)
        return pipe
