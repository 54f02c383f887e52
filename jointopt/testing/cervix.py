"""Clinical-like cervix phantoms for the IC/IS comparison (issue 28, part 4): a vaginal mould (the printed implant
in place of the clinic's applicator), an HR-CTV that wraps the cervix around the tandem and reaches 10-25 mm
into the parametria, the bladder in front, the rectum behind and the sigmoid above, each 5-10 mm from it, and the
clinic's standard applicator as the case's ``clinical_plan``: a tandem and two ovoids (Fletcher / Manchester
style), with a needle template through the ovoids (Utrecht / Venezia style) where the disease reaches beyond what
ovoids cover.

Frame as every phantom (:mod:`jointopt.testing.phantoms`): the mould's flat base (the entry face, at the
introitus) is ``z = 0`` with outward normal ``-z``; ``z`` runs along the vaginal axis to the vault and the
cervix; ``x`` is the patient's left (+) and right, ``y`` anterior (+). The tandem leaves the mould through the
cervical os at the centre of its vault, along ``+z``.

The clinic's dwell times (``clinical``): a standard loading (every tandem position weight 1, ovoid positions
0.6, needle positions 0.4) scaled so that the HR-CTV D90 is its prescription, the way a clinic normalises a
standard plan before it optimizes; ``clinical_reoptimized`` keeps every position and lets jointopt's optimizer
set the times. Deterministic (no random numbers).
"""
from __future__ import annotations

import pathlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import trimesh
import yaml

from ..dose.tg43 import dose_gy
from ..geometry.meshes import from_manifold, grid_points_in_mesh, to_manifold
from .phantoms import _CHANNEL, _DWELL, _PLANNER, _PLACEMENT_ROUND_MM, _clean, write_binary_stl
from .shapes import _bent_loft, _cosine_profile, _loft_mesh, _semi, ellipsoid_mesh

#: the mould: semi-axes (lateral, AP) at the introitus and at the vault, straight length, dome, cervix recess
MOULD_BASE_SEMI = (16.0, 12.0)
MOULD_VAULT_SEMI = (22.0, 15.0)
MOULD_LENGTH_MM = 45.0
MOULD_DOME_MM = 8.0
MOULD_RECESS = (5.0, 10.0)  # depth, radius (mm): the cervix sits in it
#: the protocol: HR-CTV 7 Gy per fraction, D2cc limits per fraction (EMBRACE II-like with EBRT), V150 cap
PRESCRIPTION_GY = 7.0
LIMITS_GY = {"bladder": 6.0, "rectum": 4.2, "sigmoid": 4.2}
#: both starts of the LP sequence (``dose.lp_starts``) for every method, the clinic's re-optimized plan included:
#: from t = 0 alone its tandem, ovoids and four needles reach HR-CTV V100 93.7 %, from both 98.6 % (issue 28)
DOSE = {"optimizer": "dose_volume", "v150_max_percent": 60, "lp_starts": ["zero", "uniform"]}
#: the applicator: ovoid source paths at this lateral offset, tandem and ovoid positions every dwell.step_mm
OVOID_X_MM = 13.0
#: the printed mould may tilt its tandem about the os by up to this (``tandem.max_tilt_deg``; the clinic's
#: applicator, the clinical_plan, keeps its straight tandem along the axis): what a custom mould can do that a
#: standard applicator cannot (tandems come straight or with 15-45 deg bends)
TANDEM_MAX_TILT_DEG = 15.0
#: the standard loading's relative weights
WEIGHTS = {"tandem": 1.0, "ovoid": 0.6, "needle": 0.4}


@dataclass(frozen=True)
class CervixVariant:
    """One phantom: the HR-CTV's lateral reach beyond the cervix on the left / right (mm), its AP and cranial
    semi-axes, the OARs' gaps to it (mm), and the needles of the template (0: tandem and ovoids only)."""

    name: str
    left_mm: float
    right_mm: float
    ap_mm: float
    cranial_mm: float
    bladder_gap_mm: float
    rectum_gap_mm: float
    sigmoid_gap_mm: float
    template_needles: int
    description: str


VARIANTS = {
    "cervix_ic": CervixVariant("cervix_ic", 12.0, 11.0, 13.0, 16.0, 7.0, 6.0, 8.0, 0,
                               "limited disease (12 / 11 mm into the left / right parametrium): tandem and ovoids"),
    "cervix_icis_left": CervixVariant("cervix_icis_left", 24.0, 12.0, 14.0, 17.0, 6.0, 5.5, 7.0, 2,
                                      "left parametrial extension (24 mm): tandem, ovoids and two left needles"),
    "cervix_icis_bilateral": CervixVariant("cervix_icis_bilateral", 22.0, 20.0, 14.0, 18.0, 6.0, 6.0, 8.0, 4,
                                           "both parametria (22 / 20 mm): tandem, ovoids and four needles"),
}


def _mould() -> tuple[trimesh.Trimesh, float]:
    fa = _cosine_profile(MOULD_BASE_SEMI[0], MOULD_VAULT_SEMI[0], MOULD_LENGTH_MM)
    fb = _cosine_profile(MOULD_BASE_SEMI[1], MOULD_VAULT_SEMI[1], MOULD_LENGTH_MM)
    loft = _bent_loft(_semi(fa, fb), straight_mm=MOULD_LENGTH_MM)
    mesh = _loft_mesh(loft, n_theta=64, n_wall=30, n_base=6, n_cap=14, cap_height_mm=MOULD_DOME_MM,
                      recess_depth_mm=MOULD_RECESS[0], recess_radius_mm=MOULD_RECESS[1])
    os_z = MOULD_LENGTH_MM + MOULD_DOME_MM - MOULD_RECESS[0]  # the os: the recess's deepest point
    return mesh, os_z


def _hr_ctv(v: CervixVariant, mould: trimesh.Trimesh, os_z: float) -> trimesh.Trimesh:
    """An ellipsoid around the cervix (its centre above the os, shifted to the side with the larger reach), less
    the mould: it fills the recess around the os and wraps the tandem's first centimetres."""
    semi_x = (MOULD_RECESS[1] + v.left_mm + MOULD_RECESS[1] + v.right_mm) / 2.0
    centre = (0.5 * (v.left_mm - v.right_mm), 0.0, os_z + 0.55 * v.cranial_mm)
    ell = ellipsoid_mesh((semi_x, v.ap_mm, v.cranial_mm), centre, subdivisions=4)
    out = from_manifold(to_manifold(ell) - to_manifold(mould))
    out.remove_unreferenced_vertices()
    return out


def _signed(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Signed distance of ``points`` to a closed mesh, positive inside, signed by winding numbers (the boolean's
    slivers in the HR-CTV make libigl's pseudonormal sign unreliable far from it)."""
    import igl

    V, F, P = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), np.asarray(points, np.float64)
    d = np.sqrt(igl.point_mesh_squared_distance(P, V, F)[0])
    return np.where(np.asarray(igl.fast_winding_number(V, F, P)) > 0.5, d, -d)


def _gap(a: trimesh.Trimesh, b: trimesh.Trimesh) -> float:
    """The vertex gap of two closed meshes (negative when they overlap)."""
    return float(min(-_signed(a.vertices, b).max(), -_signed(b.vertices, a).max()))


def _approach(mesh: trimesh.Trimesh, obstacle: trimesh.Trimesh, direction, gap_mm: float) -> trimesh.Trimesh:
    """``mesh`` (placed clear of ``obstacle`` on the side ``direction`` points to) moved against ``direction``
    until its vertex gap to ``obstacle`` is ``gap_mm``: steps of the gap still to close (the gap shrinks at most
    as fast as the move, so a step never jumps through the obstacle), then bisection; the move rounded to 1 um."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)

    def gap(t: float) -> float:
        return _gap(trimesh.Trimesh(mesh.vertices - t * d, mesh.faces, process=False), obstacle)

    g0 = gap(0.0)
    if g0 < gap_mm:
        raise ValueError("the mesh starts closer than the gap asked for")
    # the vertex gap shrinks at most as fast as the move: a step of the gap still to close never jumps through
    lo = 0.0
    while (g := gap(lo)) > gap_mm + 0.5:
        lo += g - gap_mm
    hi = lo + 1.0
    while gap(hi) > gap_mm:
        lo, hi = hi, hi + 1.0
    for _ in range(24):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if gap(mid) > gap_mm else (lo, mid)
    t = round(lo / _PLACEMENT_ROUND_MM) * _PLACEMENT_ROUND_MM
    return trimesh.Trimesh(mesh.vertices - t * d, mesh.faces, process=False)


def _oars(v: CervixVariant, target: trimesh.Trimesh, mould: trimesh.Trimesh, os_z: float):
    top = float(target.bounds[1, 2])
    # each from far on its side towards the HR-CTV; the bladder and rectum no closer than 3 mm to the mould
    bladder = ellipsoid_mesh((32.0, 16.0, 22.0), (0.0, 70.0, os_z + 2.0), subdivisions=3)
    bladder = _approach(bladder, target, (0.0, 1.0, 0.0), v.bladder_gap_mm)
    rectum = ellipsoid_mesh((13.0, 11.0, 45.0), (0.0, -60.0, os_z - 12.0), subdivisions=3)
    rectum = _approach(rectum, target, (0.0, -1.0, 0.0), v.rectum_gap_mm)
    for name in ("bladder", "rectum"):
        m, y = (bladder, 1.0) if name == "bladder" else (rectum, -1.0)
        if _gap(m, mould) < 3.0:
            m = trimesh.Trimesh(m.vertices + [0.0, 60.0 * y, 0.0], m.faces, process=False)
            m = _approach(m, mould, (0.0, y, 0.0), 3.0)
        bladder, rectum = (m, rectum) if name == "bladder" else (bladder, m)
    # the sigmoid above and behind the uterus (an anteverted uterus: the tandem passes in front of it)
    sigmoid = ellipsoid_mesh((30.0, 10.0, 9.0), (0.0, -45.0, top + 45.0), subdivisions=3)
    sigmoid = _approach(sigmoid, target, (0.0, -0.6, 0.8), v.sigmoid_gap_mm)
    return {"bladder": bladder, "rectum": rectum, "sigmoid": sigmoid}


def _tandem_length(sigmoid: trimesh.Trimesh, os_z: float, *, longest_mm: float = 50.0, clear_mm: float = 8.0) -> float:
    """The longest tandem (whole mm, at most ``longest_mm`` beyond the os) whose tip stays ``clear_mm`` from the
    sigmoid."""
    tips = np.array([[0.0, 0.0, os_z + L] for L in np.arange(longest_mm, 19.0, -1.0)])
    ok = -_signed(tips, sigmoid) >= clear_mm
    return float(longest_mm - np.argmax(ok)) if ok.any() else 20.0


def _line(p0, p1, step: float) -> np.ndarray:
    """Points every ``step`` from ``p1`` (the tip) back to ``p0``."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    L = float(np.linalg.norm(p1 - p0))
    s = np.arange(0.0, L + 1e-9, step)
    return p1 - s[:, None] * (p1 - p0) / L


def _applicator(v: CervixVariant, target: trimesh.Trimesh, oars: dict, os_z: float, tandem_len: float,
                step: float) -> list[dict]:
    """The clinic's channels: tandem, two ovoids, the template's needles; dwell positions where a clinic loads
    them (the tandem from 2.5 mm before its tip to 10 mm below the os, the ovoids' last three positions in the
    vault, the needles over the HR-CTV's lateral part)."""
    tip = np.array([0.0, 0.0, os_z + tandem_len])
    base = np.array([0.0, 0.0, 0.0])
    tan_pos = _line([0, 0, os_z - 10.0], tip - [0, 0, 2.5], step)
    chans = [{"kind": "tandem", "name": f"Tandem {tandem_len:.0f} mm", "path": [base, tip], "pos": tan_pos}]
    vault_z = MOULD_LENGTH_MM - 1.0
    for side, x in (("L", OVOID_X_MM), ("R", -OVOID_X_MM)):
        otip = np.array([x, 0.0, vault_z])
        chans.append({"kind": "ovoid", "name": f"Ovoid {side}", "path": [np.array([x, 0.0, 0.0]), otip],
                      "pos": _line(otip - [0, 0, 2 * step + 1.0], otip - [0, 0, 1.0], step)})
    holes = [(OVOID_X_MM + 4.0, 5.0), (OVOID_X_MM + 4.0, -5.0), (-OVOID_X_MM - 4.0, 5.0), (-OVOID_X_MM - 4.0, -5.0)]
    if v.template_needles == 2:
        holes = holes[:2] if v.left_mm >= v.right_mm else holes[2:]
    bounds = target.bounds
    for k, (x, y) in enumerate(holes[: v.template_needles]):
        start = np.array([x, y, vault_z])
        # as deep as the HR-CTV reaches above the hole, slightly divergent (Utrecht: 5 deg outwards)
        d = np.array([np.sign(x) * np.sin(np.radians(5.0)), 0.0, np.cos(np.radians(5.0))])
        depth = float(bounds[1, 2] - vault_z - 2.0)
        ntip = start + depth * d
        chans.append({"kind": "needle", "name": f"Needle {k + 1}", "path": [np.array([x, y, 0.0]), start, ntip],
                      "pos": _line(start + 6.0 * d, ntip - 2.5 * d, step)})
    return chans


@lru_cache(maxsize=None)
def cervix_meshes(v: CervixVariant) -> dict:
    """The phantom's meshes (cached: deterministic; callers must not modify them)."""
    mould, os_z = _mould()
    target = _hr_ctv(v, mould, os_z)
    oars = _oars(v, target, mould, os_z)
    return {"mould": mould, "os_z": os_z, "hr_ctv": target, **oars}


def write_cervix_case(out_dir: str | pathlib.Path, name: str = "cervix_icis_bilateral") -> pathlib.Path:
    """Write the phantom ``name`` (one of :data:`VARIANTS`) as ``<out_dir>/<name>.yaml`` + meshes, with its
    tandem, its needles (``interstitial``: at most the template's count) and the clinic's plan; return the
    YAML path."""
    v = VARIANTS[name]
    m = cervix_meshes(v)
    out = pathlib.Path(out_dir)
    mesh_dir = out / name
    mesh_dir.mkdir(parents=True, exist_ok=True)
    step = float(_DWELL["step_mm"])
    tandem_len = _tandem_length(m["sigmoid"], m["os_z"])
    chans = _applicator(v, m["hr_ctv"], {k: m[k] for k in LIMITS_GY}, m["os_z"], tandem_len, step)
    times = _standard_times(m["hr_ctv"], chans)
    for stem, mesh in (("implant", m["mould"]), ("hr_ctv", m["hr_ctv"]), *((k, m[k]) for k in LIMITS_GY)):
        write_binary_stl(mesh, mesh_dir / f"{stem}.stl")
    doc = {
        "name": name,
        "description": f"Clinical-like cervix phantom ({v.description}); the printed mould replaces the clinic's "
                       "applicator. Written by jointopt.testing.cervix.write_cervix_case.",
        "implant": {"mesh": f"{name}/implant.stl", "voids": []},
        "entry": {"center_mm": [0.0, 0.0, 0.0], "normal": [0.0, 0.0, -1.0], "radius_mm": 11.0},
        "targets": [{"name": "hr_ctv", "mesh": f"{name}/hr_ctv.stl", "prescription_gy": PRESCRIPTION_GY}],
        "oars": [{"name": k, "mesh": f"{name}/{k}.stl", "d2cc_limit_gy": lim} for k, lim in LIMITS_GY.items()],
        "channel": dict(_CHANNEL), "dwell": dict(_DWELL), "planner": dict(_PLANNER), "dose": dict(DOSE),
        "tandem": {"length_mm": tandem_len, "max_tilt_deg": TANDEM_MAX_TILT_DEG},
        "clinical_plan": {
            "source": _DWELL["source"], "source_description": "phantom: the case's source",
            "air_kerma_strength_U": float(_DWELL["air_kerma_strength_U"]),
            "channels": [{"number": k + 1, "name": c["name"], "kind": c["kind"],
                          "dwell_positions_mm": np.round(c["pos"], 4).tolist(),
                          "dwell_times_s": np.round(t, 4).tolist(),
                          "path_mm": np.round(np.vstack(c["path"]), 4).tolist()} for k, (c, t) in enumerate(zip(chans, times))]},
    }
    if v.template_needles:
        doc["interstitial"] = {"max_needles": v.template_needles, "max_depth_mm": 40, "oar_margin_mm": 5,
                               "separation_mm": 5, "max_exit_angle_deg": 45}
    path = out / f"{name}.yaml"
    path.write_text(yaml.safe_dump(_clean(doc), sort_keys=False, default_flow_style=None, width=110))
    return path


def _standard_times(target: trimesh.Trimesh, chans: list[dict]) -> list[np.ndarray]:
    """The standard loading scaled so that the HR-CTV's D90 is the prescription (module docstring)."""
    P = np.vstack([c["pos"] for c in chans])
    D = np.vstack([np.repeat(_unit(np.asarray(c["path"][-1]) - np.asarray(c["path"][-2]))[None], len(c["pos"]), 0)
                   for c in chans])
    w = np.concatenate([np.full(len(c["pos"]), WEIGHTS[c["kind"]]) for c in chans])
    pts = grid_points_in_mesh(target, 2.0)
    d = dose_gy(pts, P, D, w, source=_DWELL["source"], air_kerma_strength_U=float(_DWELL["air_kerma_strength_U"]))
    scale = PRESCRIPTION_GY / float(np.percentile(d, 10.0))  # D90: the dose 90 % of the volume receives
    t = w * scale
    ends = np.cumsum([len(c["pos"]) for c in chans])[:-1]
    return np.split(t, ends)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def write_all(out_dir: str | pathlib.Path) -> list[pathlib.Path]:
    return [write_cervix_case(out_dir, n) for n in VARIANTS]


__all__ = ["VARIANTS", "cervix_meshes", "write_all", "write_cervix_case"]
