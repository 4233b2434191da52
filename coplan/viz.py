"""Matplotlib pictures of scenes: the map, both sensor views, what the vehicle cannot see,
candidate plans coloured by score, and the others' predictions.

    from coplan.viz import plot_scene, save_figure
    fig, ax = plot_scene(scene, candidates=result.candidates.states, scores=result.total,
                         prediction=result.predictions, chosen=result.chosen_index)
    save_figure(fig, "scene.png")

``render_fragment`` animates a raw TFD fragment (both views, frame by frame) into a GIF.
matplotlib is imported lazily, with the non-interactive Agg backend.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from coplan.geometry import box_corners, wrap_angle
from coplan.types import MapData, PolygonType, Prediction, Provenance, Scene

VEHICLE_COLOUR = "#1f77b4"  # vehicle view
INFRA_COLOUR = "#ff7f0e"  # infrastructure view
HIDDEN_COLOUR = "#d62728"  # seen only by the infrastructure: hidden from the vehicle
EGO_COLOUR = "#2ca02c"


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_map(ax, map_data: MapData) -> None:
    """Lane centre lines and boundaries, crosswalks, stop lines and junction outlines."""
    for seg in map_data.lane_left:
        ax.plot(seg[:, 0], seg[:, 1], color="0.75", lw=0.6, zorder=1)
    for seg in map_data.lane_right:
        ax.plot(seg[:, 0], seg[:, 1], color="0.75", lw=0.6, zorder=1)
    for seg in map_data.lane_segments:
        ax.plot(seg[:, 0], seg[:, 1], color="0.88", lw=0.5, ls="--", zorder=1)
    for poly, kind in zip(map_data.polygons, map_data.polygon_type):
        if kind == PolygonType.CROSSWALK:
            ax.fill(poly[:, 0], poly[:, 1], facecolor="none", edgecolor="0.6", hatch="////", lw=0.5, zorder=1)
        elif kind == PolygonType.STOP_LINE:
            ax.plot(poly[:, 0], poly[:, 1], color="#b22222", lw=1.5, zorder=2)
        else:
            ax.fill(poly[:, 0], poly[:, 1], facecolor="0.96", edgecolor="0.85", lw=0.5, zorder=0)


def _boxes(ax, xy, heading, sizes, *, colour, fill=False, ls="-", lw=1.0, alpha=1.0, zorder=4, label=None) -> list:
    """Oriented boxes; returns the artists (so an animation can remove them)."""
    if len(xy) == 0:
        return []
    corners = box_corners(xy, heading, sizes[:, 0], sizes[:, 1])
    artists = []
    for i, c in enumerate(corners):
        artists += ax.fill(c[:, 0], c[:, 1], facecolor=colour if fill else "none", edgecolor=colour, ls=ls, lw=lw,
                           alpha=alpha, zorder=zorder, label=label if i == 0 else None)
    return artists


def plot_scene(scene: Scene, ax=None, *, candidates: np.ndarray | None = None, scores: np.ndarray | None = None,
               prediction: Prediction | None = None, chosen: int | None = None, radius: float = 60.0,
               title: str | None = None):
    """Draw one scene at its current step.

    Args:
        scene: the scene (global frame).
        candidates: [C,F,k] candidate ego plans (x, y first), coloured by ``scores`` [C].
        prediction: the others' predictions, [A,K,F,2] or conditioned [C,A,K,F,2] (then the
            ``chosen`` candidate's slice is drawn); mode opacity follows its probability.
        radius: [m] half-size of the view around the ego.
    Returns:
        (figure, axes).
    """
    plt = _plt()
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(8, 8))
    else:
        fig = ax.figure
    plot_map(ax, scene.map)
    fused, cur = scene.fused, -1
    seen = fused.valid[:, cur]
    prov = scene.provenance[:, cur]
    # History trails of the fused tracks.
    for a in range(fused.num_agents):
        ok = fused.valid[a]
        ax.plot(fused.xy[a, ok, 0], fused.xy[a, ok, 1], color="0.5", lw=0.8, zorder=3)
    # Raw views at the current step.
    for tracks, colour, label, style in ((scene.vehicle, VEHICLE_COLOUR, "vehicle view", dict(lw=2.0)),
                                         (scene.infrastructure, INFRA_COLOUR, "infrastructure view",
                                          dict(lw=1.0, ls="--"))):
        ok = tracks.valid[:, cur]
        _boxes(ax, tracks.xy[ok, cur], tracks.heading[ok, cur], tracks.sizes[ok], colour=colour,
               label=label, zorder=5, **style)
    hidden = seen & (prov == Provenance.INFRASTRUCTURE)
    _boxes(ax, fused.xy[hidden, cur], fused.heading[hidden, cur], fused.sizes[hidden], colour=HIDDEN_COLOUR,
           fill=True, alpha=0.35, label="hidden from the vehicle", zorder=4)
    e = scene.ego_index
    _boxes(ax, fused.xy[[e], cur], fused.heading[[e], cur], fused.sizes[[e]], colour=EGO_COLOUR, fill=True,
           alpha=0.8, label="ego", zorder=6)
    for t in scene.target_indices[:1]:
        ax.annotate("target", fused.xy[t, cur], textcoords="offset points", xytext=(6, 6), fontsize=8)

    if candidates is not None:
        cand = np.asarray(candidates)
        s = np.zeros(len(cand)) if scores is None else np.asarray(scores, dtype=float)
        norm = plt.Normalize(vmin=float(np.min(s)), vmax=float(np.max(s)) if np.ptp(s) > 0 else float(np.min(s)) + 1)
        cmap = plt.get_cmap("viridis")
        for i in np.argsort(s):
            ax.plot(cand[i, :, 0], cand[i, :, 1], color=cmap(norm(s[i])), lw=0.8, alpha=0.7, zorder=7)
        if chosen is not None:
            ax.plot(cand[chosen, :, 0], cand[chosen, :, 1], color="k", lw=2.0, zorder=8, label="chosen plan")
        sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
        fig.colorbar(sm, ax=ax, fraction=0.04, pad=0.02, label="candidate score")
    if prediction is not None:
        traj, prob = prediction.trajectories, prediction.probabilities
        if traj.ndim == 5:
            pick = 0 if chosen is None else chosen
            traj, prob = traj[pick], prob[pick]
        for a in range(traj.shape[0]):
            for k in range(traj.shape[1]):
                ax.plot(traj[a, k, :, 0], traj[a, k, :, 1], color="#9467bd", lw=1.0,
                        alpha=float(np.clip(0.15 + 0.85 * prob[a, k], 0, 1)), zorder=6,
                        label="predictions" if (a == 0 and k == 0) else None)
    centre = fused.xy[e, cur]
    ax.set_xlim(centre[0] - radius, centre[0] + radius)
    ax.set_ylim(centre[1] - radius, centre[1] + radius)
    ax.set_aspect("equal")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.tick_params(labelsize=7)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper right", fontsize=7)
    ax.set_title(title or scene.scene_id)
    return fig, ax


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    _plt().close(fig)
    return path


def render_fragment(fragment, map_data: MapData, path: str | Path, *, fps: int = 10, stride: int = 2,
                    radius: float = 70.0) -> Path:
    """Animate a raw TFD fragment into a GIF: vehicle view (blue), infrastructure view (orange),
    and objects only the infrastructure sees at that frame (filled red: hidden from the vehicle).

    ``stride`` raw frames per GIF frame. The view follows the AV.
    """
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter

    from coplan.data.fusion import frame_index
    from coplan.types import Tag

    veh, inf = fragment.vehicle, fragment.infrastructure
    t0 = float(veh["timestamp"].min())
    vf = frame_index(veh["timestamp"].to_numpy(), t0, 0.1)
    rf = frame_index(inf["timestamp"].to_numpy(), t0, 0.1)
    av = veh[veh["tag"] == Tag.AV]
    av_f = frame_index(av["timestamp"].to_numpy(), t0, 0.1)
    frames = np.arange(0, int(vf.max()) + 1, stride)
    fig, ax = plt.subplots(figsize=(7, 7))
    plot_map(ax, map_data)
    ax.set_aspect("equal")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.tick_params(labelsize=7)
    drawn: list = []

    def arrays(df, mask):
        sub = df[mask]
        return sub[["x", "y"]].to_numpy(), wrap_angle(sub["theta"].to_numpy()), sub[["length", "width"]].to_numpy()

    def draw(f):
        for artist in drawn:
            artist.remove()
        drawn.clear()
        vxy, vh, vs = arrays(veh, vf == f)
        rxy, rh, rs = arrays(inf, rf == f)
        drawn.extend(_boxes(ax, vxy, vh, vs, colour=VEHICLE_COLOUR, lw=2.0, label="vehicle view"))
        drawn.extend(_boxes(ax, rxy, rh, rs, colour=INFRA_COLOUR, ls="--", label="infrastructure view"))
        if len(rxy):
            # Infrastructure boxes with no vehicle box nearby: what the vehicle cannot see now.
            d = (np.linalg.norm(rxy[:, None] - vxy[None], axis=-1).min(axis=1) if len(vxy)
                 else np.full(len(rxy), np.inf))
            hide = d > 2.0
            drawn.extend(_boxes(ax, rxy[hide], rh[hide], rs[hide], colour=HIDDEN_COLOUR, fill=True, alpha=0.35,
                                label="hidden from the vehicle"))
        hit = np.flatnonzero(av_f == f)
        if hit.size:
            row = av.iloc[[hit[0]]]
            drawn.extend(_boxes(ax, row[["x", "y"]].to_numpy(), wrap_angle(row["theta"].to_numpy()),
                                row[["length", "width"]].to_numpy(), colour=EGO_COLOUR, fill=True, alpha=0.8,
                                label="ego", zorder=6))
            c = row[["x", "y"]].to_numpy()[0]
            ax.set_xlim(c[0] - radius, c[0] + radius)
            ax.set_ylim(c[1] - radius, c[1] + radius)
        legend = ax.legend(loc="upper right", fontsize=7)
        drawn.append(legend)
        ax.set_title(f"{fragment.scene_id}  t = {f * 0.1:.1f} s")
        return drawn

    anim = FuncAnimation(fig, draw, frames=frames, interval=1000 / fps)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path
