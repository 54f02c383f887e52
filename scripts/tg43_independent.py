#!/usr/bin/env python3
"""Independent TG-43 dose recomputation of an HDR brachytherapy plan from DICOM (RT Plan + RT Structure Set).

Written from the published formalism, sharing no code with jointopt (only numpy, scipy, pydicom, stdlib):
AAPM TG-43U1 (Rivard et al., Med Phys 31:633-674, 2004), 2D formalism with the line-source geometry factor::

    D_rate(r, theta) = S_K * Lambda * G_L(r, theta) / G_L(r0, theta0) * g_L(r) * F(r, theta),  r0 = 1 cm, theta0 = 90 deg
    G_L(r, theta) = beta / (L r sin(theta))  (theta != 0, 180),   1 / (r^2 - L^2/4)  on the source axis

beta = angle subtended by the active length L at the point.  theta is measured from the source's long axis,
0 deg = tip (distal) side.  Interpolation as TG-43U1 recommends: g_L linear in r, the first value below the first
tabulated radius, log-linear extrapolation through the last two nodes beyond the last; F bilinear in (r, theta),
the nearest tabulated value beyond the table's ends.  Blank F cells (inside the source) take the nearest defined
value along r at the same angle.

What is read (pyTG43-style):
* dwell positions and times from the RT Plan: ApplicationSetupSequence -> ChannelSequence ->
  BrachyControlPointSequence; a dwell is a pair of consecutive control points at the same ControlPoint3DPosition,
  its time = (delta CumulativeTimeWeight) * ChannelTotalTime / FinalCumulativeTimeWeight;
* S_K = SourceSequence ReferenceAirKermaRate (U = uGy m^2 h^-1), NOT decayed to the treatment date;
* the source model (SourceModelID / SourceManufacturer) mapped to a consensus data file prefix (``--source``
  overrides);
* source directions from the channel ROIs of the RT Structure Set (ReferencedROINumber -> OPEN_NONPLANAR contour):
  the unit tangent of the polyline at the dwell's nearest point, pointing to the channel's tip (the end where
  ControlPointRelativePosition is 0; the contour is expected connector -> tip, the relative positions confirm or
  reverse that order).

Points nearer than L/2 + 0.5 mm to a dwell centre are evaluated at that radius along the same direction
(the formalism is singular on the active core); such points are inside the catheter in practice.

Usage::

    python scripts/tg43_independent.py RP.dcm RS.dcm --points pts.csv --out dose.csv
    python scripts/tg43_independent.py RP.dcm RS.dcm --rtdose RD.dcm --tolerance-percent 1

Exit codes: 0 agreement within tolerance (or no comparison asked), 1 worse than tolerance, 2 bad input.
"""
from __future__ import annotations

import argparse
import csv
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pydicom
from scipy.interpolate import RegularGridInterpolator

MM_PER_CM = 10.0
R0_CM = 1.0
THETA0_DEG = 90.0
#: cGy/h -> Gy/s
GY_PER_S_PER_CGY_PER_H = 0.01 / 3600.0
#: points nearer than L/2 + this to a dwell centre are evaluated on that sphere (cm)
NEAR_MARGIN_CM = 0.05
SAME_POSITION_MM = 1e-3

DEFAULT_DATA_DIR = Path(__file__).resolve().parents[1] / "jointopt" / "dose" / "data"

#: (required keywords in the normalised "manufacturer model" string, data file prefix)
SOURCE_KEYWORDS = [
    (("gammamed", "plus"), "ESTRO2012_GammaMedPlus_HDR"),
    (("flexisource",), "ESTRO2012_Flexisource_HDR"),
    (("vs2000",), "ESTRO2012_VariSourceVS2000_HDR"),
    (("varisource",), "ESTRO2012_VariSourceVS2000_HDR"),
    (("m19",), "ESTRO2012_SPEC_M19_HDR"),
    (("microselectron",), "CLRP_v1_microSelectron-v2"),
    (("mhdrv2",), "CLRP_v1_microSelectron-v2"),
    (("tg186",), "Generic_TG186_HDR"),
    (("generic",), "Generic_TG186_HDR"),
]


class InputError(Exception):
    """Bad input: one line naming the file / attribute and what was expected."""


# ---------------------------------------------------------------------------------------------------------------
# source data
# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SourceData:
    prefix: str
    lambda_cgy_per_h_per_U: float
    length_cm: float
    g_r_cm: np.ndarray
    g_values: np.ndarray
    f_r_cm: np.ndarray
    f_theta_deg: np.ndarray
    f_values: np.ndarray  # (n_theta, n_r), blanks filled


def _read_table(path: Path) -> tuple[list[str], list[list[str]]]:
    if not path.is_file():
        raise InputError(f"{path}: TG-43 data file not found")
    headers, rows = [], []
    with path.open(newline="") as fh:
        for row in csv.reader(fh):
            if row and row[0].startswith("#"):
                headers.append(",".join(row))
            elif row:
                rows.append(row)
    return headers, rows


def _header_number(headers: list[str], pattern: str, path: Path, what: str) -> float:
    for line in headers:
        m = re.search(pattern, line)
        if m:
            return float(m.group(1))
    raise InputError(f"{path}: no {what} in the '#' header lines")


_LAMBDA = r"Lambda\s*=\s*([0-9]*\.?[0-9]+)"
_LENGTH = r"(?<![A-Za-z_])L(?:\s+used\s+(?:in|for)\s+G_L)?\s*=\s*([0-9]*\.?[0-9]+)\s*cm"


def load_source(prefix: str, data_dir: Path = DEFAULT_DATA_DIR) -> SourceData:
    """Parse ``<prefix>_gL.csv`` and ``<prefix>_F.csv`` (Lambda and L from their headers)."""
    data_dir = Path(data_dir)
    gpath, fpath = data_dir / f"{prefix}_gL.csv", data_dir / f"{prefix}_F.csv"
    gh, grows = _read_table(gpath)
    fh, frows = _read_table(fpath)
    lam = _header_number(gh, _LAMBDA, gpath, "Lambda")
    length = _header_number(gh, _LENGTH, gpath, "active length L")
    if abs(_header_number(fh, _LAMBDA, fpath, "Lambda") - lam) > 1e-9 or \
            abs(_header_number(fh, _LENGTH, fpath, "active length L") - length) > 1e-9:
        raise InputError(f"{prefix}: Lambda / L differ between the g_L and F headers")
    g = np.array([[float(r[0]), float(r[1])] for r in grows[1:]])
    f_r = np.array([float(v) for v in frows[0][1:]])
    thetas, vals = [], []
    for row in frows[1:]:
        try:
            th = float(row[0])
        except ValueError:  # e.g. the CLRP "phi_an" row: not an angle
            continue
        thetas.append(th)
        vals.append([float(v) if v.strip() else np.nan for v in row[1:len(f_r) + 1]])
    f = np.array(vals)
    order = np.argsort(thetas)
    f_theta, f = np.array(thetas)[order], f[order]
    for i in range(f.shape[0]):  # blank cells: nearest defined value along r (ties -> larger r)
        ok = np.flatnonzero(np.isfinite(f[i]))
        for j in np.flatnonzero(~np.isfinite(f[i])):
            d = np.abs(f_r[ok] - f_r[j])
            f[i, j] = f[i, ok[np.flatnonzero(d == d.min())[-1]]]
    return SourceData(prefix, lam, length, g[:, 0], g[:, 1], f_r, f_theta, f)


def source_prefix(model_id: str, manufacturer: str = "") -> str:
    """Map SourceModelID / SourceManufacturer (or a data file prefix) to a consensus data file prefix."""
    prefixes = {p for _, p in SOURCE_KEYWORDS}
    if model_id in prefixes:
        return model_id
    text = re.sub(r"[^a-z0-9]", "", f"{manufacturer} {model_id}".lower())
    for words, prefix in SOURCE_KEYWORDS:
        if all(w in text for w in words):
            return prefix
    raise InputError(f"RT Plan SourceSequence: SourceModelID {model_id!r} (manufacturer {manufacturer!r}) is not a "
                     f"known source; pass --source with one of {', '.join(sorted(prefixes))}")


# ---------------------------------------------------------------------------------------------------------------
# TG-43 functions (cm, degrees)
# ---------------------------------------------------------------------------------------------------------------
def geometry_factor(r_cm, theta_deg, length_cm):
    """Line-source G_L(r, theta), cm^-2; beta from the two end vectors of the active length."""
    r = np.asarray(r_cm, dtype=float)
    th = np.radians(np.asarray(theta_deg, dtype=float))
    z, y = r * np.cos(th), r * np.sin(th)
    h = 0.5 * length_cm
    # end vectors (z - h, y) and (z + h, y): |a x b| = L y, a . b = r^2 - h^2
    beta = np.arctan2(length_cm * y, z * z + y * y - h * h)
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(y > 1e-12, beta / (length_cm * np.where(y > 1e-12, y, 1.0)), 1.0 / (r * r - h * h))
    return g


def radial_dose(src: SourceData, r_cm):
    """g_L(r): linear, first value below the first node, log-linear beyond the last."""
    r = np.asarray(r_cm, dtype=float)
    rg, gg = src.g_r_cm, src.g_values
    out = np.interp(r, rg, gg)
    beyond = r > rg[-1]
    slope = math.log(gg[-1] / gg[-2]) / (rg[-1] - rg[-2])
    return np.where(beyond, gg[-1] * np.exp(slope * (r - rg[-1])), out)


def anisotropy(src: SourceData, r_cm, theta_deg):
    """F(r, theta): bilinear, nearest beyond the table's ends."""
    r = np.clip(np.asarray(r_cm, dtype=float), src.f_r_cm[0], src.f_r_cm[-1])
    th = np.clip(np.asarray(theta_deg, dtype=float), src.f_theta_deg[0], src.f_theta_deg[-1])
    interp = RegularGridInterpolator((src.f_theta_deg, src.f_r_cm), src.f_values, method="linear")
    return interp(np.stack([th.ravel(), r.ravel()], axis=1)).reshape(r.shape)


def dose_rate_per_U(src: SourceData, r_cm, theta_deg):
    """TG-43 2D dose rate per unit S_K, cGy h^-1 U^-1."""
    g_ref = geometry_factor(R0_CM, THETA0_DEG, src.length_cm)
    return (src.lambda_cgy_per_h_per_U * geometry_factor(r_cm, theta_deg, src.length_cm) / g_ref
            * radial_dose(src, r_cm) * anisotropy(src, r_cm, theta_deg))


def dose_gy(src: SourceData, points_mm, dwell_positions_mm, dwell_directions, dwell_times_s, sk_U):
    """Dose (Gy) at points (m, 3) mm from dwells (n, 3) mm with unit directions towards the tip and times (s)."""
    p = np.asarray(points_mm, dtype=float).reshape(-1, 3) / MM_PER_CM
    q = np.asarray(dwell_positions_mm, dtype=float).reshape(-1, 3) / MM_PER_CM
    u = np.asarray(dwell_directions, dtype=float).reshape(-1, 3)
    u = u / np.linalg.norm(u, axis=1, keepdims=True)
    t = np.asarray(dwell_times_s, dtype=float)
    r_min = 0.5 * src.length_cm + NEAR_MARGIN_CM
    out = np.zeros(len(p))
    for j in np.flatnonzero(t != 0):
        d = p - q[j]
        z = d @ u[j]
        y = np.linalg.norm(np.cross(d, u[j]), axis=1)
        r = np.hypot(z, y)
        theta = np.degrees(np.arctan2(y, z))
        theta = np.where(r > 0, theta, THETA0_DEG)
        r = np.maximum(r, r_min)
        out += t[j] * sk_U * dose_rate_per_U(src, r, theta) * GY_PER_S_PER_CGY_PER_H
    return out


# ---------------------------------------------------------------------------------------------------------------
# DICOM
# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Channel:
    number: int
    roi_number: int | None
    positions_mm: np.ndarray  # (k, 3)
    times_s: np.ndarray  # (k,)
    relative_positions_mm: np.ndarray  # (k,), NaN where absent


@dataclass(frozen=True, eq=False)
class Plan:
    channels: list
    sk_U: float
    model_id: str
    manufacturer: str
    reference_datetime: str


def _get(item, keyword, where):
    if keyword not in item or item.get(keyword) is None or item.get(keyword) == "":
        raise InputError(f"{where}: missing {keyword}")
    return item.get(keyword)


def read_plan(path) -> Plan:
    rp = pydicom.dcmread(str(path))
    if getattr(rp, "Modality", "") != "RTPLAN":
        raise InputError(f"{path}: not an RT Plan (Modality {getattr(rp, 'Modality', '')!r})")
    srcs = _get(rp, "SourceSequence", str(path))
    s0 = srcs[0]
    sk = float(_get(s0, "ReferenceAirKermaRate", f"{path}: SourceSequence[0]"))
    ref_dt = f"{s0.get('SourceStrengthReferenceDate', '')} {s0.get('SourceStrengthReferenceTime', '')}".strip()
    channels = []
    for a, setup in enumerate(_get(rp, "ApplicationSetupSequence", str(path))):
        for c, ch in enumerate(_get(setup, "ChannelSequence", f"{path}: ApplicationSetupSequence[{a}]")):
            where = f"{path}: ApplicationSetupSequence[{a}].ChannelSequence[{c}]"
            if "ReferencedSourceNumber" in ch and len(srcs) > 1:
                for s in srcs:
                    if s.get("SourceNumber") == ch.ReferencedSourceNumber and \
                            float(s.get("ReferenceAirKermaRate", sk)) != sk:
                        raise InputError(f"{where}: sources of different strength are not supported")
            total = float(_get(ch, "ChannelTotalTime", where))
            cps = _get(ch, "BrachyControlPointSequence", where)
            pos = np.array([[float(v) for v in _get(cp, "ControlPoint3DPosition", f"{where}.BrachyControlPoint")]
                            for cp in cps]).reshape(-1, 3)
            if len(pos) < 2:
                raise InputError(f"{where}: BrachyControlPointSequence needs at least two control points")
            if total > 0:  # an untimed channel (total time 0) may leave the weights empty
                final = float(_get(ch, "FinalCumulativeTimeWeight", where))
                w = np.array([float(_get(cp, "CumulativeTimeWeight", f"{where}.BrachyControlPoint")) for cp in cps])
                if np.any(np.diff(w) < 0) or abs(w[-1] - final) > 1e-6 * max(1.0, final):
                    raise InputError(f"{where}: CumulativeTimeWeight must rise to FinalCumulativeTimeWeight {final:g}")
            else:
                final, w = 0.0, np.zeros(len(cps))
            rel = np.array([float(cp.ControlPointRelativePosition) if cp.get("ControlPointRelativePosition")
                            not in (None, "") else np.nan for cp in cps])
            if final <= 0 and total > 0:
                raise InputError(f"{where}: FinalCumulativeTimeWeight must be > 0")
            k = np.flatnonzero(np.linalg.norm(pos[1:] - pos[:-1], axis=1) <= SAME_POSITION_MM)
            times = (w[k + 1] - w[k]) * (total / final if final > 0 else 0.0)
            roi = ch.get("ReferencedROINumber")
            channels.append(Channel(int(_get(ch, "ChannelNumber", where)), None if roi is None else int(roi),
                                    pos[k], times, rel[k]))
    return Plan(channels, sk, str(s0.get("SourceModelID", "")), str(s0.get("SourceManufacturer", "")), ref_dt)


def read_channel_polylines(path) -> dict:
    """ROI number -> (k, 3) mm polyline of its OPEN_NONPLANAR contour, in file order."""
    rs = pydicom.dcmread(str(path))
    if getattr(rs, "Modality", "") != "RTSTRUCT":
        raise InputError(f"{path}: not an RT Structure Set (Modality {getattr(rs, 'Modality', '')!r})")
    out = {}
    for item in rs.get("ROIContourSequence", []):
        for c in item.get("ContourSequence", []):
            if c.get("ContourGeometricType") == "OPEN_NONPLANAR":
                out[int(item.ReferencedROINumber)] = np.array([float(v) for v in c.ContourData]).reshape(-1, 3)
                break
    return out


def _nearest_on_polyline(poly, pts):
    """Arc-length parameter and smooth unit tangent (vertex tangents interpolated) at each point's nearest point."""
    seg = poly[1:] - poly[:-1]
    ln = np.linalg.norm(seg, axis=1)
    keep = ln > 1e-9
    poly = np.vstack([poly[:1], poly[1:][keep]])
    seg, ln = seg[keep], ln[keep]
    if len(seg) == 0:
        raise InputError("channel contour has fewer than two distinct points")
    dirs = seg / ln[:, None]
    vt = np.vstack([dirs[:1], dirs[:-1] + dirs[1:], dirs[-1:]])
    vt /= np.linalg.norm(vt, axis=1, keepdims=True)
    s_cum = np.concatenate([[0.0], np.cumsum(ln)])
    d = pts[:, None, :] - poly[None, :-1, :]
    f = np.clip(np.einsum("mnk,nk->mn", d, seg) / (ln * ln), 0.0, 1.0)
    dist = np.linalg.norm(d - f[..., None] * seg[None], axis=2)
    i = np.argmin(dist, axis=1)
    fi = f[np.arange(len(pts)), i]
    tan = (1 - fi)[:, None] * vt[i] + fi[:, None] * vt[i + 1]
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    return s_cum[i] + fi * ln[i], tan, s_cum[-1], dist[np.arange(len(pts)), i]


def dwell_directions(channel: Channel, poly: np.ndarray):
    """Unit tangents towards the tip at the channel's dwells; (directions, max distance dwell-polyline mm, reversed)."""
    s, tan, total, dist = _nearest_on_polyline(poly, channel.positions_mm)
    rel = channel.relative_positions_mm
    reverse = False
    ok = np.isfinite(rel)
    if ok.sum() >= 2 and np.ptp(rel[ok]) > 1e-6 and np.ptp(s[ok]) > 1e-6:
        reverse = np.corrcoef(s[ok], rel[ok])[0, 1] > 0  # rel grows away from the tip
    elif ok.sum() >= 1:  # one dwell: which end is it rel mm from?
        reverse = abs(s[ok][0] - rel[ok][0]) < abs(total - s[ok][0] - rel[ok][0])
    return (-tan if reverse else tan), float(dist.max(initial=0.0)), bool(reverse)


@dataclass(frozen=True, eq=False)
class Dwells:
    positions_mm: np.ndarray
    directions: np.ndarray
    times_s: np.ndarray
    notes: list


def plan_dwells(plan: Plan, polylines: dict) -> Dwells:
    pos, dirs, times, notes = [], [], [], []
    for ch in plan.channels:
        if len(ch.positions_mm) == 0:
            continue
        if ch.roi_number not in polylines:
            raise InputError(f"RT Plan channel {ch.number}: ReferencedROINumber {ch.roi_number} has no "
                             f"OPEN_NONPLANAR contour in the structure set")
        u, off, rev = dwell_directions(ch, polylines[ch.roi_number])
        if off > 1.0:
            notes.append(f"channel {ch.number}: a dwell lies {off:.2f} mm from its channel contour")
        if rev:
            notes.append(f"channel {ch.number}: contour ordered tip -> connector (by ControlPointRelativePosition)")
        pos.append(ch.positions_mm)
        dirs.append(u)
        times.append(ch.times_s)
    if not pos:
        raise InputError("RT Plan: no dwell positions (no pair of control points at one position)")
    return Dwells(np.vstack(pos), np.vstack(dirs), np.concatenate(times), notes)


@dataclass(frozen=True, eq=False)
class DoseGrid:
    points_mm: np.ndarray  # (n, 3)
    dose_gy: np.ndarray  # (n,)
    scaling_gy: float
    cap_gy: float | None


def read_rtdose(path) -> DoseGrid:
    rd = pydicom.dcmread(str(path))
    if getattr(rd, "Modality", "") != "RTDOSE":
        raise InputError(f"{path}: not an RT Dose (Modality {getattr(rd, 'Modality', '')!r})")
    if str(rd.get("DoseUnits", "")).upper() != "GY":
        raise InputError(f"{path}: DoseUnits {rd.get('DoseUnits')!r}, expected GY")
    scaling = float(_get(rd, "DoseGridScaling", str(path)))
    arr = rd.pixel_array.astype(float) * scaling
    if arr.ndim == 2:
        arr = arr[None]
    ipp = np.array([float(v) for v in rd.ImagePositionPatient])
    iop = np.array([float(v) for v in rd.ImageOrientationPatient])
    row_dir, col_dir = iop[:3], iop[3:]
    normal = np.cross(row_dir, col_dir)
    dr, dc = (float(v) for v in rd.PixelSpacing)  # row spacing (between rows), column spacing
    offs = np.array([float(v) for v in rd.get("GridFrameOffsetVector", [0.0])])
    if arr.shape[0] != len(offs):
        raise InputError(f"{path}: GridFrameOffsetVector has {len(offs)} values for {arr.shape[0]} frames")
    if offs[0] != 0.0:  # absolute (type 2): offsets are coordinates along the normal
        offs = offs - float(ipp @ normal)
    k, i, j = np.meshgrid(np.arange(arr.shape[0]), np.arange(arr.shape[1]), np.arange(arr.shape[2]), indexing="ij")
    pts = (ipp + j.reshape(-1, 1) * dc * row_dir + i.reshape(-1, 1) * dr * col_dir
           + offs[k.reshape(-1)][:, None] * normal)
    m = re.search(r"(?:cap\w*|above|saturat\w*|clipped|limit\w*)(?:\s+at)?\s*([0-9]+(?:\.[0-9]+)?)\s*Gy",
                  str(rd.get("DoseComment", "")), re.IGNORECASE)
    return DoseGrid(pts, arr.reshape(-1), scaling, float(m.group(1)) if m else None)


def compare(ref_gy, new_gy, mask):
    """Relative differences (new - ref) / ref in percent over the mask: dict of statistics."""
    rel = 100.0 * (new_gy[mask] - ref_gy[mask]) / ref_gy[mask]
    a = np.abs(rel)
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "mean": float(rel.mean()), "p50": float(np.percentile(a, 50)),
            "p95": float(np.percentile(a, 95)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "argmax": int(np.flatnonzero(mask)[np.argmax(a)])}


def min_distance_mm(points_mm, dwell_positions_mm):
    from scipy.spatial import cKDTree
    return cKDTree(dwell_positions_mm).query(points_mm)[0]


def channel_distance_mm(points_mm, polylines: dict, step_mm: float = 0.25):
    """Distance from each point to the nearest channel polyline (sampled every ``step_mm``; the error is at
    most step_mm / 2 above the exact distance)."""
    from scipy.spatial import cKDTree
    samples = []
    for poly in polylines.values():
        poly = np.asarray(poly, dtype=float).reshape(-1, 3)
        for a, b in zip(poly[:-1], poly[1:]):
            k = max(1, int(np.ceil(np.linalg.norm(b - a) / step_mm)))
            samples.append(a + np.linspace(0.0, 1.0, k, endpoint=False)[:, None] * (b - a))
        samples.append(poly[-1:])
    if not samples:
        return np.full(len(points_mm), np.inf)
    return cKDTree(np.vstack(samples)).query(points_mm)[0]


# ---------------------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------------------
def _read_points(path) -> np.ndarray:
    rows = []
    with open(path, newline="") as fh:
        for n, row in enumerate(csv.reader(fh)):
            if not row or row[0].lstrip().startswith("#"):
                continue
            try:
                rows.append([float(v) for v in row[:3]])
            except ValueError:
                if n == 0 or not rows:  # header line
                    continue
                raise InputError(f"{path}: line {n + 1}: expected x,y,z in mm") from None
    if not rows or any(len(r) != 3 for r in rows):
        raise InputError(f"{path}: expected rows x,y,z (mm)")
    return np.array(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("rtplan")
    ap.add_argument("rtstruct")
    ap.add_argument("--points", help="CSV of x,y,z (mm) dose points")
    ap.add_argument("--out", help="CSV written with x_mm,y_mm,z_mm,dose_gy (with --points)")
    ap.add_argument("--rtdose", help="RT Dose to compare with at its voxels")
    ap.add_argument("--data-dir", default=str(DEFAULT_DATA_DIR))
    ap.add_argument("--source", help="TG-43 data file prefix (default: from SourceModelID)")
    ap.add_argument("--dose-range-gy", default="1,inf", help="compare voxels with LO <= dose <= HI (Gy), 'LO,HI'")
    ap.add_argument("--min-distance-mm", type=float, default=5.0, help="compare voxels at least this far from dwells")
    ap.add_argument("--min-channel-distance-mm", type=float, default=2.0,
                    help="... and at least this far from every channel axis (not inside a catheter, where a "
                         "fraction of a degree in the source direction on the cable-side axis changes F by percent)")
    ap.add_argument("--tolerance-percent", type=float, default=1.0)
    args = ap.parse_args(argv)
    try:
        plan = read_plan(args.rtplan)
        prefix = args.source or source_prefix(plan.model_id, plan.manufacturer)
        src = load_source(prefix, Path(args.data_dir))
        polylines = read_channel_polylines(args.rtstruct)
        dw = plan_dwells(plan, polylines)
        print(f"source {prefix} (Lambda {src.lambda_cgy_per_h_per_U} cGy/h/U, L {src.length_cm} cm); "
              f"S_K {plan.sk_U:g} U as ReferenceAirKermaRate (reference {plan.reference_datetime or '?'}; "
              f"no decay applied); {len(dw.times_s)} dwells, total {dw.times_s.sum():.2f} s")
        for note in dw.notes:
            print(f"note: {note}")
        worst = 0.0
        if args.points:
            pts = _read_points(args.points)
            d = dose_gy(src, pts, dw.positions_mm, dw.directions, dw.times_s, plan.sk_U)
            if args.out:
                with open(args.out, "w", newline="") as fh:
                    wr = csv.writer(fh)
                    wr.writerow(["x_mm", "y_mm", "z_mm", "dose_gy"])
                    wr.writerows([[*map(repr, map(float, p)), repr(float(v))] for p, v in zip(pts, d)])
                print(f"wrote {len(d)} point doses to {args.out}")
            else:
                for p, v in zip(pts, d):
                    print(f"{p[0]:.2f},{p[1]:.2f},{p[2]:.2f},{v:.6g}")
        if args.rtdose:
            try:
                lo, hi = (float(v) for v in args.dose_range_gy.split(","))
            except ValueError:
                raise InputError(f"--dose-range-gy: expected LO,HI, got {args.dose_range_gy!r}") from None
            grid = read_rtdose(args.rtdose)
            if grid.cap_gy is not None:  # the comment's cap may be rounded: stay 0.1 % + one step below it
                hi = min(hi, grid.cap_gy * (1 - 1e-3) - grid.scaling_gy)
            dist = min_distance_mm(grid.points_mm, dw.positions_mm)
            sel = (grid.dose_gy >= lo) & (grid.dose_gy <= hi) & (dist >= args.min_distance_mm)
            sel[sel] &= channel_distance_mm(grid.points_mm[sel], polylines) >= args.min_channel_distance_mm
            new = np.zeros_like(grid.dose_gy)
            new[sel] = dose_gy(src, grid.points_mm[sel], dw.positions_mm, dw.directions, dw.times_s, plan.sk_U)
            st = compare(grid.dose_gy, new, sel)
            cap = f", cap {grid.cap_gy:g} Gy (DoseComment)" if grid.cap_gy is not None else ""
            print(f"RT Dose comparison: {st['n']} of {grid.dose_gy.size} voxels ({lo:g} <= D <= {hi:g} Gy{cap}, "
                  f">= {args.min_distance_mm:g} mm from every dwell, >= {args.min_channel_distance_mm:g} mm from "
                  f"every channel axis); grid step {grid.scaling_gy:.3g} Gy")
            if st["n"] == 0:
                raise InputError(f"{args.rtdose}: no voxel in the chosen dose range and distance")
            print("  |rel diff| %   median     p95      p99      max    mean(signed)")
            print(f"               {st['p50']:7.3f}  {st['p95']:7.3f}  {st['p99']:7.3f}  {st['max']:7.3f}"
                  f"  {st['mean']:+7.3f}")
            k = st["argmax"]
            print(f"  max at {np.round(grid.points_mm[k], 1).tolist()} mm: RT Dose {grid.dose_gy[k]:.4g} Gy, "
                  f"recomputed {new[k]:.4g} Gy, {dist[k]:.1f} mm from the nearest dwell")
            worst = st["max"]
            verdict = "PASS" if worst <= args.tolerance_percent else "FAIL"
            print(f"{verdict}: max |difference| {worst:.3f} % (tolerance {args.tolerance_percent:g} %)")
        return 0 if worst <= args.tolerance_percent else 1
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (OSError, pydicom.errors.InvalidDicomError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
