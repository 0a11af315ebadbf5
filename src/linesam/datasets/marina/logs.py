"""Parsers for the St. Pere Pescador marina logs, exactly as published (Ribas et al., 2008).

All logs are text with Latin-1 header bytes and CRLF line ends; ``%`` starts a comment line;
fields are separated by spaces or tabs; column 0 is the logger time in Unix seconds (except
``_SETUP.log``). Every malformed line is an :class:`~linesam.errors.InputError` naming the file,
the line number and the field. Parsers return column arrays plus the line counts they saw, so a
caller can report that every line of a file was accounted for.

Files (prefix ``_040825_1735_``) and columns after the time:

* ``SETUP``: ``range [m], bin size [m], angular step [rad]`` (one row, no time);
* ``IS``: ``sensorTime [ms], transducerAngle [rad], bin_1 .. bin_N`` intensities 0-255, with
  ``N = range / bin size`` (500); large, so it is streamed in chunks (:func:`stream_is`);
* ``IS_timestamps``: ``sensorTime [ms]``;
* ``DVL`` (SonTek Argonaut, 32 columns in all): date and time (wrong: use column 0), water
  velocity xyz [cm/s], its status, bottom velocity xyz [cm/s], its status, bottom ranges 1-3,
  amplitudes 1-3, percent good, heading, pitch, roll, temperature, pressure, power level, slosv,
  elosv, distance travelled x, y. Status 1 is valid; 32767 marks an invalid value;
* ``MTI`` (Xsens MTi; the header's names are wrong): ``roll, pitch, yaw [deg], gyro xyz
  [rad/s], acceleration xyz [m/s^2]``;
* ``DGPS``: ``latitude, longitude`` (NMEA ``ddmm.mmmm``), status, altitude, geoid altitude, true
  course, magnetic course [deg], speed [kn], speed [km/h].
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from linesam.errors import InputError

PREFIX = "_040825_1735_"
INVALID = 32767.0

DVL_COLUMNS = [
    "time", "year", "month", "day", "hour", "minute", "second",
    "water_vx", "water_vy", "water_vz", "water_status",
    "bottom_vx", "bottom_vy", "bottom_vz", "bottom_status",
    "range1", "range2", "range3", "amp1", "amp2", "amp3", "percent_good",
    "heading", "pitch", "roll", "temperature", "pressure", "power", "slosv", "elosv",
    "distance_x", "distance_y",
]
MTI_COLUMNS = ["time", "roll", "pitch", "yaw", "gyro_x", "gyro_y", "gyro_z",
               "acc_x", "acc_y", "acc_z"]
DGPS_COLUMNS = ["time", "latitude", "longitude", "status", "altitude", "geoid_altitude",
                "true_course", "magnetic_course", "speed_kn", "speed_kmh"]


@dataclass
class LineCounts:
    """What a parser saw: data rows, comment lines, blank lines, total lines."""

    data: int = 0
    comments: int = 0
    blank: int = 0

    @property
    def total(self) -> int:
        return self.data + self.comments + self.blank


@dataclass
class Table:
    """Columns by name (float arrays), the file and its line counts, and each data row's line
    number in the file (for messages)."""

    path: Path
    columns: dict[str, NDArray[np.float64]]
    counts: LineCounts
    line_numbers: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))

    def __getitem__(self, name: str) -> NDArray[np.float64]:
        return self.columns[name]

    def __len__(self) -> int:
        return self.counts.data


def _lines(path: Path) -> Iterator[tuple[int, str]]:
    try:
        fh = path.open("r", encoding="latin-1", newline="")
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    with fh:
        for n, raw in enumerate(fh, start=1):
            yield n, raw.rstrip("\r\n")


def _data_lines(path: Path, counts: LineCounts) -> Iterator[tuple[int, list[str]]]:
    """``(line number, fields)`` of the data lines; comments and blank lines are counted."""
    for n, line in _lines(path):
        s = line.strip()
        if not s:
            counts.blank += 1
        elif s.startswith("%"):
            counts.comments += 1
        else:
            yield n, s.split()


def _floats(path: Path, n: int, parts: list[str], names: list[str]) -> list[float]:
    out = []
    for name, text in zip(names, parts, strict=True):
        try:
            v = float(text)
        except ValueError:
            raise InputError(f"{path}:{n}: field {name}: not a number: {text!r}") from None
        if not math.isfinite(v):
            raise InputError(f"{path}:{n}: field {name}: not a finite number: {text!r}")
        out.append(v)
    return out


def check_time(path: Path, time: NDArray, lines: NDArray) -> None:
    """Times must not decrease from one row to the next."""
    back = np.flatnonzero(np.diff(time) < 0)
    if len(back):
        i = back[0] + 1
        raise InputError(f"{path}:{lines[i]}: field time: {float(time[i])!r} is earlier "
                         f"than {float(time[i - 1])!r} on line {lines[i - 1]} "
                         "(time must not decrease)")


def check_bounds(t: Table, name: str, lo: float, hi: float, unit: str = "") -> None:
    """Every value of column ``name`` in ``[lo, hi]``, else an error naming the first row."""
    v = t[name]
    out = np.flatnonzero((v < lo) | (v > hi))
    if len(out):
        i = out[0]
        raise InputError(f"{t.path}:{t.line_numbers[i]}: field {name}: {float(v[i])!r} is "
                         f"outside [{lo:g}, {hi:g}]{unit}")


def read_table(path: str | Path, names: list[str], min_fields: int | None = None) -> Table:
    """Read a whitespace-separated numeric log with ``%`` comments.

    Rows must have exactly ``len(names)`` fields (or at least ``min_fields``, the rest being
    ignored); every value must be a finite number and a ``time`` column must not decrease; an
    empty data section is an error.
    """
    p = Path(path)
    counts = LineCounts()
    rows: list[list[float]] = []
    numbers: list[int] = []
    need = len(names)
    for n, parts in _data_lines(p, counts):
        if len(parts) != need and not (min_fields and len(parts) >= min_fields):
            raise InputError(f"{p}:{n}: expected {need} fields, found {len(parts)} "
                             f"(truncated or malformed line)")
        rows.append(_floats(p, n, parts[:need], names))
        numbers.append(n)
        counts.data += 1
    if not rows:
        raise InputError(f"{p}: no data rows")
    arr = np.array(rows, dtype=float)
    lines = np.array(numbers, dtype=np.int64)
    if "time" in names:
        check_time(p, arr[:, names.index("time")], lines)
    return Table(p, {nm: arr[:, i] for i, nm in enumerate(names)}, counts, lines)


@dataclass(frozen=True)
class SonarSetup:
    """``range`` [m], ``bin_size`` [m], ``step`` [rad]; ``n_bins`` = range / bin size."""

    range: float
    bin_size: float
    step: float

    @property
    def n_bins(self) -> int:
        return round(self.range / self.bin_size)


#: plausible sonar set-ups: range [m], bin size [m], angular step [rad], bins per beam
SETUP_LIMITS = {"range": (0.1, 1000.0), "bin_size": (1e-3, 100.0), "step": (1e-4, np.pi)}
MAX_BINS = 100_000


def read_setup(path: str | Path) -> SonarSetup:
    """The sonar set-up; implausible values (outside :data:`SETUP_LIMITS`, a range that is not
    a whole number of bins, fewer than 1 or more than :data:`MAX_BINS` bins) are errors."""
    t = read_table(path, ["range", "bin_size", "step"])
    if len(t) != 1:
        raise InputError(f"{t.path}: expected one setup row, found {len(t)}")
    for name, (lo, hi) in SETUP_LIMITS.items():
        check_bounds(t, name, lo, hi)
    setup = SonarSetup(float(t["range"][0]), float(t["bin_size"][0]), float(t["step"][0]))
    ratio = setup.range / setup.bin_size
    where = f"{t.path}:{t.line_numbers[0]}: field bin_size"
    if not 1 <= setup.n_bins <= MAX_BINS:
        raise InputError(f"{where}: range / bin size = {ratio:g} bins per beam (1 to "
                         f"{MAX_BINS} expected)")
    if abs(ratio - setup.n_bins) > 1e-6 * setup.n_bins:
        raise InputError(f"{where}: range / bin size = {ratio:g} is not a whole number of bins")
    return setup


def read_dvl(path: str | Path) -> Table:
    """DVL log (velocities in [-32768, 32767] cm/s, the sensor's 16-bit range, else an
    :class:`InputError` naming the row); adds ``bottom_valid`` / ``water_valid`` flags
    (status 1 and no 32767 in the velocities) and velocities in m/s (``*_mps``); invalid rows
    are kept, flagged."""
    t = read_table(path, DVL_COLUMNS)
    for kind in ("water", "bottom"):
        for a in "xyz":  # 16-bit cm/s (32767: no measurement); beyond it a velocity is noise
            check_bounds(t, f"{kind}_v{a}", -32768.0, INVALID, " cm/s")
        v = np.stack([t[f"{kind}_v{a}"] for a in "xyz"], axis=1)
        ok = (t[f"{kind}_status"] == 1) & np.all(v != INVALID, axis=1)
        t.columns[f"{kind}_valid"] = ok.astype(float)
        for i, a in enumerate("xyz"):
            t.columns[f"{kind}_v{a}_mps"] = np.where(ok, v[:, i] / 100.0, np.nan)
    return t


def read_mti(path: str | Path) -> Table:
    """MTi log; attitude angles must lie in [-360, 360] deg."""
    t = read_table(path, MTI_COLUMNS)
    for name in ("roll", "pitch", "yaw"):
        check_bounds(t, name, -360.0, 360.0, " deg")
    return t


def nmea_to_degrees(v: NDArray) -> NDArray:
    """NMEA ``dddmm.mmmm`` to decimal degrees (4212.225 -> 42 + 12.225 / 60)."""
    v = np.asarray(v, dtype=float)
    deg = np.trunc(v / 100.0)
    return deg + (v - 100.0 * deg) / 60.0


def read_dgps(path: str | Path) -> Table:
    """DGPS log; adds ``lat_deg`` / ``lon_deg`` decimal degrees (north and east positive)."""
    t = read_table(path, DGPS_COLUMNS)
    check_bounds(t, "latitude", -9000.0, 9000.0, " (NMEA ddmm.mmmm)")
    check_bounds(t, "longitude", -18000.0, 18000.0, " (NMEA dddmm.mmmm)")
    t.columns["lat_deg"] = nmea_to_degrees(t["latitude"])
    t.columns["lon_deg"] = nmea_to_degrees(t["longitude"])
    return t


def read_is_timestamps(path: str | Path) -> Table:
    return read_table(path, ["time", "sensor_ms"])


@dataclass
class BeamChunk:
    """A chunk of consecutive sonar beams: ``time`` [s], ``sensor_ms``, ``angle`` [rad]
    (transducer angle), ``bins`` (n, n_bins) uint8 intensities, ``line_numbers``."""

    time: NDArray[np.float64]
    sensor_ms: NDArray[np.float64]
    angle: NDArray[np.float64]
    bins: NDArray[np.uint8]
    line_numbers: NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.time)


def _bad_bin(path: Path, n: int, fields: list[str]) -> list[int]:
    """Raise the error naming the first field of ``fields`` that is not an integer."""
    for i, x in enumerate(fields):
        try:
            int(x)
        except ValueError:
            raise InputError(f"{path}:{n}: field bin{i + 1}: not an integer: {x!r}") from None
    raise AssertionError("unreachable: int() failed on the whole row only")


def stream_is(path: str | Path, n_bins: int, chunk: int = 512,
              counts: LineCounts | None = None) -> Iterator[BeamChunk]:
    """Stream the sonar log in chunks of ``chunk`` beams (memory stays O(chunk * n_bins)).

    Each data row must have ``3 + n_bins`` fields: finite time, sensor time and angle (time
    never decreasing), then intensities that are integers 0-255. ``counts`` (if given) is filled
    with the lines seen.
    """
    p = Path(path)
    counts = counts if counts is not None else LineCounts()
    need = 3 + n_bins
    buf_t, buf_ms, buf_a, buf_b, buf_n = [], [], [], [], []
    seen = 0
    last_t, last_n = -math.inf, 0

    def flush() -> BeamChunk:
        bins = np.array(buf_b, dtype=np.int64)
        out = BeamChunk(np.array(buf_t), np.array(buf_ms), np.array(buf_a),
                        bins.astype(np.uint8), np.array(buf_n, dtype=np.int64))
        for lst in (buf_t, buf_ms, buf_a, buf_b, buf_n):
            lst.clear()
        return out

    for n, parts in _data_lines(p, counts):
        if len(parts) != need:
            raise InputError(f"{p}:{n}: expected {need} fields (time, sensor time, angle and "
                             f"{n_bins} bins), found {len(parts)}")
        t, ms, a = _floats(p, n, parts[:3], ["time", "sensorTime", "transducerAngle"])
        if t < last_t:
            raise InputError(f"{p}:{n}: field time: {t!r} is earlier than {last_t!r} on line "
                             f"{last_n} (time must not decrease)")
        last_t, last_n = t, n
        try:
            bins = [int(x) for x in parts[3:]]
        except ValueError:
            bins = _bad_bin(p, n, parts[3:])
        if min(bins) < 0 or max(bins) > 255:
            bad = next(i for i, x in enumerate(bins) if not 0 <= x <= 255)
            raise InputError(f"{p}:{n}: field bin{bad + 1}: {bins[bad]} is outside 0-255")
        buf_t.append(t)
        buf_ms.append(ms)
        buf_a.append(a)
        buf_b.append(bins)
        buf_n.append(n)
        counts.data += 1
        seen += 1
        if len(buf_t) >= chunk:
            yield flush()
    if buf_t:
        yield flush()
    if seen == 0:
        raise InputError(f"{p}: no sonar beams")


@dataclass
class MarinaLogs:
    """The navigation logs of one mission (the sonar log is streamed separately)."""

    folder: Path
    setup: SonarSetup
    dvl: Table
    mti: Table
    dgps: Table
    is_timestamps: Table | None
    #: (lat, lon) [deg] of the map frame's origin; ``None``: the first valid DGPS fix. A time
    #: window (:func:`window_logs`) keeps the whole mission's origin (the wall map's frame)
    dgps_origin: tuple[float, float] | None = None
    #: the rows' time window [s, Unix] when cut by :func:`window_logs`, else ``None``
    window: tuple[float, float] | None = None

    def counts(self) -> dict[str, dict[str, int]]:
        out = {}
        for name, t in (("DVL", self.dvl), ("MTI", self.mti), ("DGPS", self.dgps),
                        ("IS_timestamps", self.is_timestamps)):
            if t is not None:
                c = t.counts
                out[name] = {"data": c.data, "comments": c.comments, "blank": c.blank,
                             "total": c.total}
        out["DVL"]["invalid_bottom"] = int((self.dvl["bottom_valid"] == 0).sum())
        out["DVL"]["invalid_water"] = int((self.dvl["water_valid"] == 0).sum())
        return out

    @property
    def is_path(self) -> Path:
        return self.folder / f"{PREFIX}IS.log"


def _rows(t: Table, keep: NDArray[np.bool_]) -> Table:
    """The rows ``keep`` of ``t`` (its comment and blank line counts kept, data rows counted
    anew)."""
    c = LineCounts(int(keep.sum()), t.counts.comments, t.counts.blank)
    return Table(t.path, {k: v[keep] for k, v in t.columns.items()}, c, t.line_numbers[keep])


def window_logs(logs: MarinaLogs, t0: float, t1: float) -> MarinaLogs:
    """The navigation logs' rows (DVL, MTi, DGPS, sonar beam times) with ``t0 <= time <= t1``
    [s, Unix], in the whole mission's map frame (:attr:`MarinaLogs.dgps_origin` set to its
    first valid fix), so that a window's positions and the wall map share one frame."""
    if not t1 > t0:
        raise InputError(f"{logs.folder}: time window [{t0:.3f}, {t1:.3f}] s is empty")
    ok = logs.dgps["status"] > 0
    origin = logs.dgps_origin
    if origin is None and ok.any():
        i = int(np.flatnonzero(ok)[0])
        origin = (float(logs.dgps["lat_deg"][i]), float(logs.dgps["lon_deg"][i]))

    def cut(t: Table) -> Table:
        return _rows(t, (t["time"] >= t0) & (t["time"] <= t1))

    ts = logs.is_timestamps
    return MarinaLogs(logs.folder, logs.setup, cut(logs.dvl), cut(logs.mti), cut(logs.dgps),
                      None if ts is None else cut(ts), origin, (float(t0), float(t1)))


def load_logs(folder: str | Path, prefix: str = PREFIX) -> MarinaLogs:
    f = Path(folder)
    if not f.is_dir():
        raise InputError(f"{f}: no such folder")
    ts = f / f"{prefix}IS_timestamps.log"
    return MarinaLogs(
        f, read_setup(f / f"{prefix}SETUP.log"), read_dvl(f / f"{prefix}DVL.log"),
        read_mti(f / f"{prefix}MTI.log"), read_dgps(f / f"{prefix}DGPS.log"),
        read_is_timestamps(ts) if ts.exists() else None,
    )


@dataclass(frozen=True)
class Event:
    """One record of the merged stream: ``time`` [s], ``source`` ("DVL", "MTI", "DGPS", "IS"),
    ``index`` (row of that log, 0-based) and, for a sonar beam, ``beam`` (angle, bins)."""

    time: float
    source: str
    index: int
    beam: tuple[float, NDArray[np.uint8]] | None = None

    def __lt__(self, other: Event) -> bool:  # heapq.merge orders by time, then source
        return (self.time, self.source) < (other.time, other.source)


def event_stream(logs: MarinaLogs, is_path: str | Path | None = None) -> Iterator[Event]:
    """All records of the mission merged into one time-ordered stream (stable per source);
    the sonar log, when given, is streamed chunk by chunk, never loaded whole."""
    import heapq

    def table_events(name: str, t: Table) -> Iterator[Event]:
        order = np.argsort(t["time"], kind="stable")
        for i in order:
            yield Event(float(t["time"][i]), name, int(i))

    def beam_events() -> Iterator[Event]:
        k = 0
        for chunk in stream_is(is_path, logs.setup.n_bins):
            for j in range(len(chunk)):
                yield Event(float(chunk.time[j]), "IS", k, (float(chunk.angle[j]), chunk.bins[j]))
                k += 1

    sources = [table_events("DVL", logs.dvl), table_events("MTI", logs.mti),
               table_events("DGPS", logs.dgps)]
    if is_path is not None:
        sources.append(beam_events())
    yield from heapq.merge(*sources)
