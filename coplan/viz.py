"""Matplotlib pictures of scenes: the map, both sensor views, what the vehicle cannot see,
candidate plans coloured by score, and the others' predictions.

    from coplan.viz import plot_plan, plot_plan_panels, plot_scene, save_figure
    fig, ax = plot_scene(scene, candidates=result.candidates.states, scores=result.total,
                         prediction=result.predictions, chosen=result.chosen_index)
    fig, ax = plot_plan(scene, result)                  # the same, from a PlanResult
    fig = plot_plan_panels(scene, result)               # (a) the two sensor views, (b) the plan
    save_figure(fig, "scene.png")
    animate_plans([(scene_0, result_0), (scene_1, result_1), ...], "episode.gif")

``render_fragment`` animates a raw TFD fragment (both views, frame by frame) into a GIF;
``animate_episode`` a closed-loop episode's ground truth (the ego, its route and goal, the
scenario's scripted road users highlighted).
matplotlib is imported lazily, with the non-interactive Agg backend.

Every artist drawn for a scene element carries a ``gid`` naming what it is (``GIDS``), so a
figure can be checked programmatically: ``artists_by_gid(ax)["hidden_box"]`` are the boxes
of the agents hidden from the vehicle (``hidden_from_vehicle``), one per agent.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from coplan.geometry import box_corners, wrap_angle
from coplan.types import MapData, PlanResult, PolygonType, Prediction, Provenance, Scene, Tag

VEHICLE_COLOUR = "#1f77b4"  # vehicle view
INFRA_COLOUR = "#ff7f0e"  # infrastructure view
HIDDEN_COLOUR = "#d62728"  # seen only by the infrastructure: hidden from the vehicle
EGO_COLOUR = "#2ca02c"
PREDICTION_COLOUR = "#9467bd"  # the others' predicted modes
PLAN_COLOUR = "#e377c2"  # the refined plan

#: gid -> what the artists with that gid show.
GIDS = {
    "vehicle_box": "a box of the vehicle's own view at the current step",
    "infra_box": "a box of the infrastructure's view at the current step",
    "hidden_box": "a fused agent seen only by the infrastructure now (hidden from the vehicle)",
    "ego_box": "the ego",
    "agent_box": "a fused agent at the current step (drawn when the raw views are not)",
    "history": "a fused agent's history trail",
    "candidate": "one candidate plan, coloured by its score",
    "chosen": "the chosen candidate",
    "plan": "the refined plan",
    "prediction": "one predicted mode of one agent (opacity = probability)",
    "target": "the TARGET_AGENT's marker",
}


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_map(ax, map_data: MapData, *, labels: bool = False) -> None:
    """Lane centre lines and boundaries, crosswalks, stop lines and junction outlines.

    ``labels``: give the first artist of each kind a legend label (the demo picture's legend
    names everything drawn)."""
    named: set[str] = set()

    def label(name: str) -> str | None:
        if not labels or name in named:
            return None
        named.add(name)
        return name

    for seg in list(map_data.lane_left) + list(map_data.lane_right):
        ax.plot(seg[:, 0], seg[:, 1], color="0.75", lw=0.6, zorder=1, label=label("lane boundary"))
    for seg in map_data.lane_segments:
        ax.plot(seg[:, 0], seg[:, 1], color="0.88", lw=0.5, ls="--", zorder=1, label=label("lane centre line"))
    for poly, kind in zip(map_data.polygons, map_data.polygon_type):
        if kind == PolygonType.CROSSWALK:
            ax.fill(poly[:, 0], poly[:, 1], facecolor="none", edgecolor="0.6", hatch="////", lw=0.5, zorder=1,
                    label=label("crosswalk"))
        elif kind == PolygonType.STOP_LINE:
            ax.plot(poly[:, 0], poly[:, 1], color="#b22222", lw=1.5, zorder=2, label=label("stop line"))
        else:
            ax.fill(poly[:, 0], poly[:, 1], facecolor="0.96", edgecolor="0.85", lw=0.5, zorder=0,
                    label=label("junction"))


def _axes_relative_to(ax, origin: np.ndarray, centre: np.ndarray, radius: float) -> None:
    """Ticks and labels in metres relative to ``origin`` [2] (the ego), the artists staying in
    map coordinates (so ``artists_by_gid`` still gives map positions)."""
    from matplotlib.ticker import FixedLocator, FuncFormatter

    step = next(s for s in (5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1e3, 1e4, 1e5, 1e6, 1e7) if radius / s <= 5)
    for axis, o, c in ((ax.xaxis, origin[0], centre[0]), (ax.yaxis, origin[1], centre[1])):
        lo, hi = np.floor((c - o - radius) / step), np.ceil((c - o + radius) / step)
        axis.set_major_locator(FixedLocator(o + step * np.arange(lo, hi + 1)))
        axis.set_major_formatter(FuncFormatter(lambda v, _, o=o: f"{round(v - o):d}"))
    ax.set_xlabel(f"x relative to the ego [m] (ego at x = {origin[0]:.1f} m)")
    ax.set_ylabel(f"y relative to the ego [m] (ego at y = {origin[1]:.1f} m)")


def _boxes(ax, xy, heading, sizes, *, colour, fill=False, ls="-", lw=1.0, alpha=1.0, zorder=4, label=None,
           gid=None) -> list:
    """Oriented boxes, one artist each; returns the artists (so an animation can remove them)."""
    if len(xy) == 0:
        return []
    corners = box_corners(xy, heading, sizes[:, 0], sizes[:, 1])
    artists = []
    for i, c in enumerate(corners):
        artists += ax.fill(c[:, 0], c[:, 1], facecolor=colour if fill else "none", edgecolor=colour, ls=ls, lw=lw,
                           alpha=alpha, zorder=zorder, label=label if i == 0 else None, gid=gid)
    return artists


def hidden_from_vehicle(scene: Scene, step: int = -1) -> np.ndarray:
    """[H] int64 rows of ``scene.fused`` the vehicle does not see at ``step`` but the infrastructure does.

    A fused track whose row at that step came from the infrastructure alone
    (``Provenance.INFRASTRUCTURE``): occluded from the vehicle, out of its range, or missed by
    its sensor, and known to the ego only through V2X. The ego itself is never in it.
    """
    rows = np.flatnonzero(scene.fused.valid[:, step] & (scene.provenance[:, step] == Provenance.INFRASTRUCTURE))
    return rows[rows != scene.ego_index].astype(np.int64)


def artists_by_gid(ax) -> dict[str, list]:
    """The artists of ``ax`` drawn by this module, grouped by their gid (see ``GIDS``)."""
    out: dict[str, list] = {g: [] for g in GIDS}
    for artist in list(ax.lines) + list(ax.patches) + list(ax.collections):
        gid = artist.get_gid()
        if gid in out:
            out[gid].append(artist)
    return out


def _score_norm(scores: np.ndarray):
    plt = _plt()
    lo, hi = float(np.min(scores)), float(np.max(scores))
    if not np.isfinite(lo) or not np.isfinite(hi):
        lo, hi = 0.0, 1.0
    return plt.Normalize(vmin=min(lo, 0.0), vmax=hi if hi > min(lo, 0.0) else min(lo, 0.0) + 1.0)


def _in_view(xy: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """[N] bool: points [N,2] inside the square view of half-size ``radius`` around ``centre``."""
    return np.all(np.abs(np.asarray(xy).reshape(-1, 2) - centre[None]) <= radius, axis=-1)


def plot_scene(scene: Scene, ax=None, *, candidates: np.ndarray | None = None, scores: np.ndarray | None = None,
               prediction: Prediction | None = None, chosen: int | None = None, plan: np.ndarray | None = None,
               radius: float = 60.0, title: str | None = None, views: bool = True, history: bool = True,
               colorbar: bool = True, legend: bool = True, score_norm=None, max_candidates: int | None = None,
               centre: np.ndarray | None = None):
    """Draw one scene at its current step.

    Args:
        scene: the scene (global frame).
        ax: axes to draw into (default: a new 8 x 8 in figure).
        candidates: [C,F,k] candidate ego plans (x, y first), coloured by ``scores`` [C]
            (viridis; candidates scoring 0, i.e. failing a gate, thin and faint).
        prediction: the others' predictions, [A,K,F,2] or conditioned [C,A,K,F,2] (then the
            ``chosen`` candidate's slice is drawn); each mode's opacity follows its probability,
            agents hidden from the vehicle in red; only agents that start inside the view.
        chosen: index of the chosen candidate (drawn black on top).
        plan: [F,k] the refined plan (x, y first), drawn dashed pink over the chosen candidate.
        radius: [m] half-size of the square view around ``centre``.
        centre: [2] the view's centre [m] (default: the ego's current position).
        views: draw the raw boxes of both sensor views (vehicle solid blue, infrastructure
            dashed orange); False: the fused agents' boxes in grey instead. The fused agents
            hidden from the vehicle are filled red either way.
        history: draw the fused agents' history trails.
        colorbar / legend: add them; ``score_norm`` fixes the colour scale (a matplotlib Normalize),
            e.g. across the frames of an animation.
        max_candidates: draw at most this many candidates (the best ones; None: all).
    Returns:
        (figure, axes). Artists carry gids (``GIDS``); ``artists_by_gid(ax)`` groups them.
    """
    plt = _plt()
    if ax is None:
        fig, ax = plt.subplots(figsize=(8, 8))
    else:
        fig = ax.figure
    plot_map(ax, scene.map, labels=legend)
    fused, cur = scene.fused, -1
    e = scene.ego_index
    centre = fused.xy[e, cur] if centre is None else np.asarray(centre, dtype=np.float64)
    if history:
        trail_label = f"history ({fused.timestamps[-1] - fused.timestamps[0]:.1f} s, fused)"
        for a in range(fused.num_agents):
            ok = fused.valid[a]
            if ok.any() and _in_view(fused.xy[a, ok][-1:], centre, radius * 1.2)[0]:
                ax.plot(fused.xy[a, ok, 0], fused.xy[a, ok, 1], color="0.55", lw=0.7, zorder=3, gid="history",
                        label=trail_label)
                trail_label = None
    if views:
        for tracks, colour, label, gid, style in (
                (scene.vehicle, VEHICLE_COLOUR, "vehicle view", "vehicle_box", dict(lw=1.8)),
                (scene.infrastructure, INFRA_COLOUR, "infrastructure view", "infra_box", dict(lw=1.0, ls="--"))):
            ok = tracks.valid[:, cur].copy()  # never write into the scene's arrays
            if tracks is scene.vehicle:
                ok &= tracks.tags != Tag.AV
            _boxes(ax, tracks.xy[ok, cur], tracks.heading[ok, cur], tracks.sizes[ok], colour=colour,
                   label=label, zorder=5, gid=gid, **style)
    hidden = hidden_from_vehicle(scene)
    if not views:
        rest = np.setdiff1d(np.flatnonzero(fused.valid[:, cur]), np.append(hidden, e))
        _boxes(ax, fused.xy[rest, cur], fused.heading[rest, cur], fused.sizes[rest], colour="0.35", lw=0.9,
               label="agents (fused)", zorder=5, gid="agent_box")
    _boxes(ax, fused.xy[hidden, cur], fused.heading[hidden, cur], fused.sizes[hidden], colour=HIDDEN_COLOUR,
           fill=True, alpha=0.45, label=f"hidden from the vehicle ({len(hidden)})", zorder=4, gid="hidden_box")
    _boxes(ax, fused.xy[[e], cur], fused.heading[[e], cur], fused.sizes[[e]], colour=EGO_COLOUR, fill=True,
           alpha=0.85, label="ego", zorder=9, gid="ego_box")
    for t in scene.target_indices[:1]:
        ax.plot(*fused.xy[t, cur], marker="*", ms=9, color="k", ls="none", zorder=10, gid="target",
                label="target agent")
        ax.annotate("target", fused.xy[t, cur], textcoords="offset points", xytext=(6, 6), fontsize=8, zorder=10)

    if candidates is not None:
        cand = np.asarray(candidates)
        s = np.zeros(len(cand)) if scores is None else np.asarray(scores, dtype=float)
        norm = score_norm or _score_norm(s)
        cmap = plt.get_cmap("viridis")
        order = np.argsort(s, kind="stable")
        if max_candidates is not None:
            order = order[-max_candidates:]
        for i in order[::-1]:  # best first, so that the labelled line has the best score's colour
            zero = s[i] <= 0
            ax.plot(cand[i, :, 0], cand[i, :, 1], color=cmap(norm(s[i])), lw=0.5 if zero else 1.2,
                    alpha=0.25 if zero else 0.9, zorder=7, gid="candidate",
                    label=f"candidates ({len(order)}; colour: score, faint: gated to 0)" if i == order[-1] else None)
        if chosen is not None:
            ax.plot(cand[chosen, :, 0], cand[chosen, :, 1], color="k", lw=2.2, zorder=8, gid="chosen",
                    label=f"chosen candidate (score {s[chosen]:.2f})")
        if colorbar:
            sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
            fig.colorbar(sm, ax=ax, fraction=0.04, pad=0.02, label="candidate score (total)")
    if plan is not None:
        p = np.asarray(plan)
        ax.plot(p[:, 0], p[:, 1], color=PLAN_COLOUR, lw=1.6, ls="--", zorder=8.5, gid="plan", label="refined plan")
    if prediction is not None:
        traj, prob = prediction.trajectories, prediction.probabilities
        if traj.ndim == 5:
            pick = 0 if chosen is None else chosen
            traj, prob = traj[pick], prob[pick]
        row_of = {str(i): r for r, i in enumerate(fused.ids.tolist())}
        hidden_ids = set(fused.ids[hidden].tolist())
        labelled = set()
        for a in range(traj.shape[0]):
            aid = str(prediction.agent_ids[a])
            r = row_of.get(aid)
            start = fused.xy[r, cur] if r is not None else traj[a, 0, 0]
            if not _in_view(start[None], centre, radius)[0]:
                continue
            colour = HIDDEN_COLOUR if aid in hidden_ids else PREDICTION_COLOUR
            kind = "predictions of hidden agents" if aid in hidden_ids else "predictions (chosen candidate)"
            for k in np.argsort(prob[a]):
                path = np.vstack([start[None], traj[a, k]])
                ax.plot(path[:, 0], path[:, 1], color=colour, lw=1.1,
                        alpha=float(np.clip(0.1 + 0.9 * prob[a, k], 0, 1)), zorder=6, gid="prediction",
                        label=kind if kind not in labelled else None)
                labelled.add(kind)
    ax.set_xlim(centre[0] - radius, centre[0] + radius)
    ax.set_ylim(centre[1] - radius, centre[1] + radius)
    ax.set_aspect("equal")
    _axes_relative_to(ax, fused.xy[e, cur], centre, radius)
    ax.tick_params(labelsize=7)
    if legend:
        ax.legend(loc="upper right", fontsize=7, framealpha=0.85)
    ax.set_title(title or scene.scene_id, fontsize=10)
    return fig, ax


def plot_plan(scene: Scene, result: PlanResult, ax=None, **kwargs):
    """``plot_scene`` of a ``PlanResult``: its candidates by total score, the chosen one, the refined
    plan, and the others' predictions conditioned on the chosen candidate. ``kwargs`` go to
    ``plot_scene``. Returns (figure, axes)."""
    kwargs.setdefault("title", f"{scene.scene_id}: plan ({result.solver.solver}, {result.solver.status})")
    return plot_scene(scene, ax, candidates=result.candidates.states, scores=result.total,
                      prediction=result.predictions, chosen=result.chosen_index, plan=result.trajectory.states,
                      **kwargs)


def plot_plan_panels(scene: Scene, result: PlanResult | None = None, *, radius: float = 45.0,
                     title: str | None = None):
    """A two-panel figure: (a) what each sensor sees (both views' boxes, the agents hidden from
    the vehicle highlighted, history trails); (b) the plan (``plot_plan``), when ``result`` is given.

    Returns the figure (its axes: ``fig.axes[0]`` the views, ``fig.axes[1]`` the plan).
    """
    plt = _plt()
    n = 1 if result is None else 2
    fig, axes = plt.subplots(1, n, figsize=(8 * n, 8), squeeze=False)
    axes = axes[0]
    hidden = hidden_from_vehicle(scene)
    seen_v = int((scene.vehicle.valid[:, -1] & (scene.vehicle.tags != Tag.AV)).sum())
    seen_i = int(scene.infrastructure.valid[:, -1].sum())
    plot_scene(scene, axes[0], radius=radius,
               title=f"(a) sensor views: vehicle sees {seen_v}, infrastructure {seen_i}, "
                     f"hidden from the vehicle {len(hidden)}")
    if result is not None:
        plot_plan(scene, result, axes[1], radius=radius, views=False,
                  title=f"(b) {len(result.total)} candidates by score, predictions under the chosen one")
    if title:
        fig.suptitle(title, fontsize=12)
    fig.tight_layout()
    return fig


def animate_plans(frames, path: str | Path, *, fps: float = 5.0, radius: float = 45.0, title: str | None = None,
                  dpi: int = 80) -> Path:
    """Animate a sequence of plans (a replay of a fragment's samples or a closed-loop episode) as a GIF.

    Args:
        frames: sequence of ``(scene, result)`` pairs, ``result`` a ``PlanResult`` or None (only
            the scene then); one GIF frame each, drawn with ``plot_plan`` on a fixed score scale.
        path: output ``.gif``.
        fps: frames per second.
        radius: [m] half-size of the view around the ego.
    Returns:
        ``path``.
    """
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter

    frames = list(frames)
    if not frames:
        raise ValueError("animate_plans: no frames")
    totals = [r.total for _, r in frames if r is not None]
    norm = _score_norm(np.concatenate(totals)) if totals else None
    fig, ax = plt.subplots(figsize=(7, 7))
    if norm is not None:
        sm = plt.cm.ScalarMappable(norm=norm, cmap=plt.get_cmap("viridis"))
        fig.colorbar(sm, ax=ax, fraction=0.04, pad=0.02, label="candidate score (total)")

    def draw(i):
        ax.clear()
        scene, result = frames[i]
        head = f"{title}  " if title else ""
        label = f"{head}{scene.scene_id}  step {i + 1}/{len(frames)}"
        if result is None:
            plot_scene(scene, ax, radius=radius, colorbar=False, title=label)
        else:
            plot_plan(scene, result, ax, radius=radius, colorbar=False, score_norm=norm, title=label)
        return []

    anim = FuncAnimation(fig, draw, frames=len(frames), interval=1000 / fps)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    anim.save(path, writer=PillowWriter(fps=fps), dpi=dpi)
    plt.close(fig)
    return path


def animate_episode(truth, map_data: MapData, path: str | Path, *, highlight=(), route_xy=None, goal_xy=None,
                    title: str = "", stride: int = 2, radius: float = 45.0, dpi: int = 70) -> Path:
    """Animate a closed-loop episode's ground truth as a GIF (``stride`` 0.1 s frames per GIF frame).

    Args:
        truth:     ``coplan.sim.truth.GroundTruth`` of the episode (``ego_id`` set; any ``AgentTracks``
                   with ``ego_index``, ``present`` and 10 Hz ``timestamps``).
        map_data:  the map drawn underneath (``plot_map``).
        path:      output ``.gif``.
        highlight: ids of road users drawn filled in the infrastructure colour (the scenario's
                   scripted actors: a parked truck, a pedestrian, a lead car).
        route_xy:  [N,2] the ego's route, drawn dashed; goal_xy: [2] the goal, a star.
        radius:    [m] half-size of the view around the ego.
    Returns:
        ``path``.
    """
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter

    ego = truth.ego_index
    if ego is None:
        raise ValueError("animate_episode: the truth has no ego")
    marked = np.isin(truth.ids.astype(str), [str(h) for h in highlight])
    frames = np.arange(0, truth.num_frames, max(1, int(stride)))
    fig, ax = plt.subplots(figsize=(6, 6))
    plot_map(ax, map_data)
    if route_xy is not None:
        ax.plot(route_xy[:, 0], route_xy[:, 1], color=EGO_COLOUR, lw=1.0, ls="--", zorder=2)
    if goal_xy is not None:
        ax.plot([goal_xy[0]], [goal_xy[1]], marker="*", ms=12, color=EGO_COLOUR, zorder=3)
    ax.set_aspect("equal")
    ax.ticklabel_format(useOffset=False, style="plain")
    ax.tick_params(labelsize=6)
    drawn: list = []

    def draw(f):
        for artist in drawn:
            artist.remove()
        drawn.clear()
        here = truth.present[:, f]
        rest = here & ~marked
        rest[ego] = False
        st, sz = truth.states[:, f], truth.sizes[:, :2]
        drawn.extend(_boxes(ax, st[rest, :2], st[rest, 2], sz[rest], colour=VEHICLE_COLOUR, lw=1.0))
        hi = here & marked
        drawn.extend(_boxes(ax, st[hi, :2], st[hi, 2], sz[hi], colour=INFRA_COLOUR, fill=True, alpha=0.7, zorder=5))
        if here[ego]:
            drawn.extend(_boxes(ax, st[[ego], :2], st[[ego], 2], sz[[ego]], colour=EGO_COLOUR, fill=True, alpha=0.85,
                                zorder=6))
            c = st[ego, :2]
            ax.set_xlim(c[0] - radius, c[0] + radius)
            ax.set_ylim(c[1] - radius, c[1] + radius)
        ax.set_title(f"{title}  t = {f * truth.dt:.1f} s", fontsize=8)
        return drawn

    anim = FuncAnimation(fig, draw, frames=frames, interval=1000 * truth.dt * max(1, int(stride)))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    anim.save(path, writer=PillowWriter(fps=max(1.0, 1.0 / (truth.dt * max(1, int(stride))))), dpi=dpi)
    plt.close(fig)
    return path


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    _plt().close(fig)
    return path


def render_fragment(fragment, map_data: MapData, path: str | Path, *, fps: int = 10, stride: int = 2,
                    radius: float = 70.0, progress: bool = False) -> Path:
    """Animate a raw TFD fragment into a GIF: vehicle view (blue), infrastructure view (orange),
    and objects only the infrastructure sees at that frame (filled red: hidden from the vehicle).

    ``stride`` raw frames per GIF frame. The view follows the AV. ``progress``: a tqdm bar
    over the GIF frames (the CLI's ``coplan render``).
    """
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter

    from coplan.data.fusion import frame_index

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
    from tqdm import tqdm

    with tqdm(total=len(frames), desc=f"render {fragment.scene_id}", unit="frame", disable=not progress) as bar:
        anim.save(path, writer=PillowWriter(fps=fps), progress_callback=lambda i, n: bar.update(1))
    plt.close(fig)
    return path
