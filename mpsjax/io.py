"""Simulation results in HDF5 (``result.h5``) with an XDMF index (``result.xmf``) for ParaView.

Layout of ``result.h5``::

    /                         attrs: rho, g, particle_spacing, dt, reference_height, ..., dim,
                                     config (resolved YAML text), status, message, format, format_version
    /probes/<NAME>/time       float64 (T,), resizable     group attrs: units, kind, reference, ...
    /probes/<NAME>/value      float64 (T,), resizable
    /diagnostics/time         float64 (T,), resizable
    /diagnostics/<SERIES>     one row per diagnostics time; ppe_iterations int64, ppe_residual float64,
                              extra series created on first use (rows without a value hold the fill value:
                              NaN for floats, -1 for integers; attribute 'fill_value')
    /snapshots/<NNNNNN>/      attr time; position (N, dim), velocity (N, dim), pressure (N,), kind (N,) int8,
                              extras (bool stored as int8 with attr 'bool'); 2D runs also carry
                              velocity3 (N, 3), the velocity padded with zeros, used only by the XDMF file

Every append is flushed, so a run that dies still leaves a readable file with everything written so far.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Self
from xml.sax.saxutils import escape, quoteattr

import h5py
import numpy as np

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "KIND_DUMMY",
    "KIND_FLUID",
    "KIND_WALL",
    "REQUIRED_ATTRS",
    "Result",
    "ResultWriter",
    "read_result",
    "read_snapshot",
    "resolve_result_path",
]

FORMAT = "mpsjax-result"
FORMAT_VERSION = 1
RESULT_FILE = "result.h5"
KIND_FLUID, KIND_WALL, KIND_DUMMY = 0, 1, 2
REQUIRED_ATTRS = ("rho", "g", "particle_spacing", "dt", "reference_height")
STATUSES = ("running", "completed", "failed")
_RESERVED_ATTRS = ("config", "status", "message", "dim", "format", "format_version")
_CORE_DIAGNOSTICS = {"ppe_iterations": np.int64, "ppe_residual": np.float64}
_PARAVIEW_ONLY = "paraview_only"
_CHUNK = 4096


def resolve_result_path(path: str | Path) -> Path:
    """Return the HDF5 file for ``path``: the path itself if it is a file name, else ``path/result.h5``."""
    p = Path(path)
    if p.suffix in (".h5", ".hdf5") or p.is_file():
        return p
    return p / RESULT_FILE


def _attr_value(key: str, value: Any) -> Any:
    """Convert a Python value into something h5py stores as an attribute (nested data goes to JSON)."""
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (str, bool, int, float, np.generic)):
        return value
    if value is None or isinstance(value, Mapping):
        return json.dumps(value)
    arr = np.asarray(value)
    if arr.dtype.kind in "biuf":
        return arr
    if arr.dtype.kind in "US" and arr.ndim == 1:
        return [str(v) for v in arr]
    try:
        return json.dumps(value)
    except TypeError as exc:
        raise TypeError(f"attribute {key!r}: cannot store value of type {type(value).__name__}") from exc


def _py_value(value: Any) -> Any:
    """Convert an attribute read by h5py back into plain Python / numpy values."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray) and value.dtype.kind == "O":
        return [v.decode() if isinstance(v, bytes) else v for v in value.tolist()]
    return value


def _attrs_dict(attrs: h5py.AttributeManager) -> dict[str, Any]:
    return {k: _py_value(v) for k, v in attrs.items()}


def _as_1d(name: str, values: Any, dtype: Any = np.float64) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(values, dtype=dtype))
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {arr.shape}")
    return arr


def _append(ds: h5py.Dataset, values: np.ndarray) -> None:
    n0 = ds.shape[0]
    ds.resize((n0 + values.shape[0],))
    ds[n0:] = values


def _float_array(values: Any) -> np.ndarray:
    """Keep float32/float64 as given (ParaView reads both); anything else becomes float64."""
    arr = np.asarray(values)
    if arr.dtype == np.float32 or arr.dtype == np.float64:
        return arr
    return arr.astype(np.float64)


def _xdmf_number_type(dtype: np.dtype) -> tuple[str, int]:
    kind = {"f": "Float", "i": "Int", "u": "UInt"}[dtype.kind]
    if dtype.itemsize == 1:
        kind = {"Int": "Char", "UInt": "UChar"}[kind]
    return kind, dtype.itemsize


def _open_read(path: Path) -> h5py.File:
    """Open for reading without HDF5 file locking, so a file that a running simulation writes can be read."""
    try:
        return h5py.File(path, "r", locking=False)
    except (TypeError, ValueError, OSError):
        # old HDF5 without the locking property, or the file is open in this process with other flags
        return h5py.File(path, "r")


class ResultWriter:
    """Incremental writer of DIR/result.h5; every append is flushed so the file stays readable if a run dies.

    ``path`` is the run directory (created if needed) or the ``.h5`` file itself. The XDMF index
    ``<stem>.xmf`` beside it is rewritten after every snapshot. For 2D runs the geometry is written as
    ``XY`` (ParaView pads z = 0) and the velocity is exposed through an extra ``velocity3`` dataset
    padded with a zero z component, because ParaView's XDMF readers expect 3-component vectors.

    Used as a context manager, an exception sets status 'failed' (with the exception text as message)
    before closing; a clean exit while the status is still 'running' sets 'completed'.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        attrs: dict,
        config_yaml: str,
        probes: dict[str, dict],
        dim: int,
    ) -> None:
        if dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {dim}")
        missing = [k for k in REQUIRED_ATTRS if k not in attrs]
        if missing:
            raise ValueError(f"ResultWriter attrs missing required keys: {missing}")
        reserved = [k for k in _RESERVED_ATTRS if k in attrs]
        if reserved:
            raise ValueError(f"ResultWriter attrs may not set reserved keys: {reserved}")
        self.path = resolve_result_path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.xdmf_path = self.path.with_suffix(".xmf")
        self.dim = dim
        self._snapshots: list[dict[str, Any]] = []
        # no HDF5 file lock: other processes (plotting, ParaView) may read the file while the run goes on
        self._file: h5py.File | None = h5py.File(self.path, "w", locking=False)
        f = self._file
        for key, value in attrs.items():
            f.attrs[key] = _attr_value(key, value)
        f.attrs["dim"] = dim
        f.attrs["config"] = config_yaml
        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["created"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        f.attrs["status"] = "running"
        f.attrs["message"] = ""
        pg = f.create_group("probes")
        for name, meta in probes.items():
            if "/" in name or not name:
                raise ValueError(f"invalid probe name {name!r}")
            g = pg.create_group(name)
            for key, value in meta.items():
                g.attrs[key] = _attr_value(key, value)
            for ds_name in ("time", "value"):
                self._create_series(g, ds_name, np.float64)
        dg = f.create_group("diagnostics")
        self._create_series(dg, "time", np.float64)
        for name, dtype in _CORE_DIAGNOSTICS.items():
            self._create_series(dg, name, dtype)
        f.create_group("snapshots")
        f.flush()

    # ------------------------------------------------------------------ helpers
    @property
    def file(self) -> h5py.File:
        """The open h5py file (raises if the writer was closed)."""
        if self._file is None:
            raise RuntimeError(f"ResultWriter for {self.path} is closed")
        return self._file

    @property
    def closed(self) -> bool:
        """True once close() has run."""
        return self._file is None

    @staticmethod
    def _create_series(group: h5py.Group, name: str, dtype: Any, initial: int = 0) -> h5py.Dataset:
        dtype = np.dtype(dtype)
        fill = -1 if dtype.kind in "iu" else np.nan
        ds = group.create_dataset(
            name, shape=(initial,), maxshape=(None,), chunks=(_CHUNK,), dtype=dtype, fillvalue=fill
        )
        ds.attrs["fill_value"] = fill
        return ds

    # ------------------------------------------------------------------ series
    def append_probes(self, time: np.ndarray, values: dict[str, np.ndarray]) -> None:
        """Append samples (shape (T,)) at ``time`` (shape (T,)) to the named probes; others are untouched."""
        t = _as_1d("time", time)
        pg = self.file["probes"]
        unknown = [k for k in values if k not in pg]
        if unknown:
            raise KeyError(f"unknown probes {unknown}; declared: {list(pg)}")
        arrays = {}
        for name, v in values.items():
            arr = _as_1d(f"probe {name}", v)
            if arr.shape != t.shape:
                raise ValueError(f"probe {name}: {arr.shape[0]} values for {t.shape[0]} times")
            arrays[name] = arr
        for name, arr in arrays.items():
            _append(pg[name]["time"], t)
            _append(pg[name]["value"], arr)
        self.file.flush()

    def append_diagnostics(self, time: np.ndarray, **series: np.ndarray) -> None:
        """Append diagnostics rows; all series stay aligned with /diagnostics/time (missing rows = fill)."""
        t = _as_1d("time", time)
        dg = self.file["diagnostics"]
        n0 = dg["time"].shape[0]
        arrays = {}
        for name, v in series.items():
            if name == "time" or "/" in name:
                raise ValueError(f"invalid diagnostics name {name!r}")
            raw = np.atleast_1d(np.asarray(v))
            if name in dg:
                dtype = dg[name].dtype
            elif name in _CORE_DIAGNOSTICS:
                dtype = np.dtype(_CORE_DIAGNOSTICS[name])
            else:
                dtype = np.dtype(np.int64 if raw.dtype.kind in "biu" else np.float64)
            arr = _as_1d(f"diagnostics {name}", raw, dtype)
            if arr.shape != t.shape:
                raise ValueError(f"diagnostics {name}: {arr.shape[0]} values for {t.shape[0]} times")
            arrays[name] = arr
        for name, arr in arrays.items():
            if name not in dg:
                self._create_series(dg, name, arr.dtype, initial=n0)
        _append(dg["time"], t)
        for name in dg:
            if name == "time":
                continue
            ds = dg[name]
            ds.resize((n0 + t.shape[0],))
            if name in arrays:
                ds[n0:] = arrays[name]
        self.file.flush()

    # ------------------------------------------------------------------ snapshots
    def write_snapshot(
        self,
        time: float,
        position: Any,
        velocity: Any,
        pressure: Any,
        kind: Any,
        **extra: Any,
    ) -> str:
        """Store a particle snapshot as /snapshots/NNNNNN, rewrite the XDMF index; return the group name."""
        pos = _float_array(position)
        vel = _float_array(velocity)
        prs = _float_array(pressure)
        knd = np.asarray(kind)
        n = pos.shape[0] if pos.ndim == 2 else -1
        if pos.shape != (n, self.dim):
            raise ValueError(f"position: expected shape (N, {self.dim}), got {pos.shape}")
        if vel.shape != (n, self.dim):
            raise ValueError(f"velocity: expected shape ({n}, {self.dim}), got {vel.shape}")
        if prs.shape != (n,):
            raise ValueError(f"pressure: expected shape ({n},), got {prs.shape}")
        if knd.shape != (n,):
            raise ValueError(f"kind: expected shape ({n},), got {knd.shape}")
        extras: dict[str, tuple[np.ndarray, bool]] = {}
        for name, v in extra.items():
            if name in ("position", "velocity", "pressure", "kind", "velocity3", "time") or "/" in name:
                raise ValueError(f"invalid extra snapshot dataset name {name!r}")
            arr = np.asarray(v)
            if arr.ndim == 0 or arr.shape[0] != n:
                raise ValueError(f"extra {name}: leading dimension must be N={n}, got shape {arr.shape}")
            is_bool = arr.dtype.kind == "b"
            if is_bool:
                arr = arr.astype(np.int8)
            elif arr.dtype.kind == "f":
                arr = _float_array(arr)
            elif arr.dtype.kind not in "iu":
                raise ValueError(f"extra {name}: unsupported dtype {arr.dtype}")
            extras[name] = (arr, is_bool)

        name = f"{len(self._snapshots):06d}"
        g = self.file["snapshots"].create_group(name)
        g.attrs["time"] = float(time)
        g.create_dataset("position", data=pos)
        g.create_dataset("velocity", data=vel)
        g.create_dataset("pressure", data=prs)
        g.create_dataset("kind", data=knd.astype(np.int8))
        if self.dim == 2:
            vel3 = np.zeros((n, 3), dtype=vel.dtype)
            vel3[:, :2] = vel
            ds = g.create_dataset("velocity3", data=vel3)
            ds.attrs[_PARAVIEW_ONLY] = True
        for key, (arr, is_bool) in extras.items():
            ds = g.create_dataset(key, data=arr)
            if is_bool:
                ds.attrs["bool"] = True
        self.file.flush()
        fields = {key: (g[key].dtype, g[key].shape) for key in g}
        self._snapshots.append({"name": name, "time": float(time), "n": n, "fields": fields})
        self._write_xdmf()
        return name

    def _write_xdmf(self) -> None:
        """Rewrite the XDMF temporal collection atomically (write a temporary file, then rename)."""
        h5name = self.path.name
        geometry = "XY" if self.dim == 2 else "XYZ"
        vector = "velocity3" if self.dim == 2 else "velocity"

        def item(snap: str, field: str, dtype: np.dtype, shape: tuple[int, ...]) -> str:
            number, precision = _xdmf_number_type(dtype)
            dims = " ".join(str(s) for s in shape)
            ref = escape(f"{h5name}:/snapshots/{snap}/{field}")
            return (
                f'<DataItem Dimensions="{dims}" NumberType="{number}" Precision="{precision}" '
                f'Format="HDF">{ref}</DataItem>'
            )

        lines = [
            '<?xml version="1.0" ?>',
            '<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>',
            '<Xdmf Version="2.0">',
            "  <Domain>",
            '    <Grid Name="particles" GridType="Collection" CollectionType="Temporal">',
        ]
        for s in self._snapshots:
            snap, fields, n = s["name"], s["fields"], s["n"]
            lines += [
                f'      <Grid Name="{snap}" GridType="Uniform">',
                f'        <Time Value="{s["time"]!r}"/>',
                f'        <Topology TopologyType="Polyvertex" NumberOfElements="{n}" NodesPerElement="1"/>',
                f'        <Geometry GeometryType="{geometry}">',
                "          " + item(snap, "position", *fields["position"]),
                "        </Geometry>",
            ]
            for field, (dtype, shape) in fields.items():
                if field == "position" or (field == "velocity" and self.dim == 2):
                    continue
                if len(shape) == 1:
                    atype = "Scalar"
                elif len(shape) == 2 and shape[1] == 3:
                    atype = "Vector"
                else:
                    continue  # e.g. 2-component extras: ParaView cannot show them as vectors
                label = "velocity" if field == vector else field
                lines += [
                    f'        <Attribute Name={quoteattr(label)} AttributeType="{atype}" Center="Node">',
                    "          " + item(snap, field, dtype, shape),
                    "        </Attribute>",
                ]
            lines.append("      </Grid>")
        lines += ["    </Grid>", "  </Domain>", "</Xdmf>", ""]
        tmp = self.xdmf_path.with_name(self.xdmf_path.name + ".tmp")
        tmp.write_text("\n".join(lines))
        os.replace(tmp, self.xdmf_path)

    def update_attrs(self, **attrs: Any) -> None:
        """Replace root attributes that changed during the run (a grown model's particle slots)."""
        for key, value in attrs.items():
            self.file.attrs[key] = _attr_value(key, value)

    # ------------------------------------------------------------------ status / lifetime
    def set_status(self, status: str, message: str = "") -> None:
        """Set root attributes 'status' (running, completed or failed) and 'message'; flushed at once."""
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
        self.file.attrs["status"] = status
        self.file.attrs["message"] = message
        self.file.flush()

    @property
    def status(self) -> str:
        """Current root 'status' attribute."""
        return _py_value(self.file.attrs["status"])

    def flush(self) -> None:
        """Flush HDF5 buffers to disk."""
        self.file.flush()

    def close(self) -> None:
        """Flush and close the file; safe to call twice."""
        if self._file is not None:
            try:
                self._file.flush()
            finally:
                self._file.close()
                self._file = None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if self._file is not None:
                if exc is not None:
                    self.set_status("failed", f"{type(exc).__name__}: {exc}")
                elif self.status == "running":
                    self.set_status("completed")
        finally:
            self.close()


@dataclass(frozen=True)
class Result:
    """Everything in a result.h5 except the particle snapshots (read those with read_snapshot)."""

    attrs: dict
    config: str
    probes: dict[str, tuple[np.ndarray, np.ndarray]]
    probe_attrs: dict[str, dict]
    diagnostics: dict[str, np.ndarray]
    snapshot_times: np.ndarray
    snapshot_names: list[str]
    path: Path | None = None

    @property
    def status(self) -> str:
        """Root 'status' attribute ('running', 'completed' or 'failed')."""
        return str(self.attrs.get("status", ""))


def read_result(path: str | Path) -> Result:
    """Read attributes, probes, diagnostics and the snapshot index of a result file (or its directory)."""
    p = resolve_result_path(path)
    with _open_read(p) as f:
        attrs = _attrs_dict(f.attrs)
        config = str(attrs.pop("config", ""))
        probes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        probe_attrs: dict[str, dict] = {}
        for name, g in f.get("probes", {}).items():
            t, v = g["time"][()], g["value"][()]
            n = min(len(t), len(v))  # guards against a run killed between the two appends
            probes[name] = (t[:n], v[:n])
            probe_attrs[name] = _attrs_dict(g.attrs)
        diagnostics: dict[str, np.ndarray] = {}
        if "diagnostics" in f:
            dg = f["diagnostics"]
            n = min((dg[k].shape[0] for k in dg), default=0)
            diagnostics = {k: dg[k][:n] for k in dg}
        names = sorted(f.get("snapshots", {}).keys())
        times = np.array([float(f["snapshots"][k].attrs["time"]) for k in names], dtype=np.float64)
    return Result(
        attrs=attrs,
        config=config,
        probes=probes,
        probe_attrs=probe_attrs,
        diagnostics=diagnostics,
        snapshot_times=times,
        snapshot_names=names,
        path=p,
    )


def read_snapshot(path: str | Path, name_or_index: str | int) -> dict[str, Any]:
    """Read one snapshot by group name ('000003') or index (negative counts from the end).

    Returns the arrays position, velocity, pressure, kind and any extras (bool extras as bool), plus
    'time' as a float. The ParaView-only ``velocity3`` is left out.
    """
    p = resolve_result_path(path)
    with _open_read(p) as f:
        snaps = f["snapshots"]
        names = sorted(snaps.keys())
        if isinstance(name_or_index, (int, np.integer)):
            if not names:
                raise IndexError(f"{p} has no snapshots")
            name = names[int(name_or_index)]
        else:
            name = str(name_or_index).rstrip("/").rsplit("/", 1)[-1]
            if name not in snaps:
                raise KeyError(f"snapshot {name_or_index!r} not in {p} (have {len(names)})")
        g = snaps[name]
        out: dict[str, Any] = {}
        for key, ds in g.items():
            if ds.attrs.get(_PARAVIEW_ONLY, False):
                continue
            arr = ds[()]
            out[key] = arr.astype(bool) if ds.attrs.get("bool", False) else arr
        out["time"] = float(g.attrs["time"])
    return out
