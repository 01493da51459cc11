"""The dashboards: Rerun blueprints as code, over the entity paths of ``teleop.recording.entities``.

``tracking`` (the default): both robots in 3D, joint and proxy positions, the error norm inside
the S_I / S_A bands with the envelope, at their tight radii (the paper's radii as printed are
there but hidden: toggle them in the blueprint panel). ``stability``: V(t) under its bound, age
at use against dbar, the external torques against their bounds, control torques and saturation.
``network``: the added delay per message, its histogram, loss/duplicate/reorder/reject counts.
``timing``: tick period against dt, overruns. ``passivity`` (the live viewer's for ``tdpa``):
the observed energy of each port and the passivity controller's damping over time, the
energy it dissipated, the input energy each port counts and receives, the limit's ticks.
``wave`` (the live viewer's for ``wave``): the energy that entered the channel at each port
(their sum, the channel's stored energy, is never negative), each receiver's energy reserve,
the joints whose rebuilt wave the energy limit clipped, and the rebuild's lag.
"""

from __future__ import annotations

from collections.abc import Callable

from teleop.recording import entities as ent
from teleop.recording.sdk import rrb

#: every dashboard opens on the simulated-time timeline
_TIME = ent.SIM_TIME


def _panels(view: rrb.ContainerLike) -> rrb.Blueprint:
    return rrb.Blueprint(
        view,
        # collapsed: the time bar and play controls without the streams tree (more room for
        # the plots; a click expands it)
        rrb.TimePanel(timeline=_TIME, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False,
    )


def _series(name: str, contents: list[str], **kw: object) -> rrb.TimeSeriesView:
    # legend top right: the transients are on the left, runs settle by the right end
    return rrb.TimeSeriesView(name=name, origin="/", contents=contents,
                              plot_legend=rrb.PlotLegend(corner="RightTop", visible=True),
                              **kw)  # type: ignore[arg-type]


def _run_info() -> rrb.Container:
    """The recording's provenance: scenario text, certificate, run info."""
    return rrb.Tabs(
        rrb.TextDocumentView(origin=ent.META_SCENARIO, name="scenario"),
        rrb.TextDocumentView(origin=ent.META_CERTIFICATE, name="certificate"),
        rrb.TextDocumentView(origin=ent.META_RUN, name="run"),
        name="run info",
    )


def _events() -> rrb.TextLogView:
    return rrb.TextLogView(origin=ent.EVENTS_ROOT, name="violations")


#: the 3D camera: behind the two bases (master at +y on the left, slave at -y on the right, see
#: teleop.recording.world.WORLD_OFFSET_M), raised so that a planar arm (z = 0) and an upright
#: one both show; the robots reach along +x
EYE_POSITION = (-1.4, 0.0, 5.0)
EYE_TARGET = (0.9, 0.0, 0.0)


def world_view() -> rrb.Spatial3DView:
    return rrb.Spatial3DView(
        name="robots (master left, slave right)", origin=ent.WORLD,
        contents=[f"+ {ent.WORLD}/**"],
        eye_controls=rrb.EyeControls3D(position=EYE_POSITION, look_target=EYE_TARGET,
                                       eye_up=(0.0, 0.0, 1.0)))


def tracking() -> rrb.Blueprint:
    positions = _series("positions q and proxies qh", [
        ent.site_vector("master", "q"), ent.site_vector("slave", "q"),
        ent.site_vector("master", "qh"), ent.site_vector("slave", "qh")])
    error = _series(
        "||q_m - q_s|| in S_I / S_A (tight radii; paper as printed: hidden)",
        [ent.ERROR_NORM, ent.ERROR_ENVELOPE, ent.BAND_S_I, ent.BAND_S_A,
         ent.BAND_S_I_PAPER, ent.BAND_S_A_PAPER],
        overrides={ent.BAND_S_I_PAPER: rrb.EntityBehavior(visible=False),
                   ent.BAND_S_A_PAPER: rrb.EntityBehavior(visible=False)})
    proxy = _series("robot-proxy and proxy-proxy errors",
                    [f"{ent.ERROR_ROOT}/robot_proxy/**", ent.ERROR_PROXY_PROXY])
    return _panels(rrb.Tabs(
        rrb.Horizontal(
            rrb.Vertical(world_view(), _events(), row_shares=[3, 1]),
            rrb.Vertical(positions, error, proxy),
            column_shares=[2, 3],
            name="tracking",
        ),
        _run_info(),
    ))


def stability() -> rrb.Blueprint:
    lyap = _series("V(t) and its bound (eq. 61)", [ent.STABILITY_V, ent.STABILITY_V_BOUND])
    age = _series("age at use vs dbar", [f"{ent.DELAY_ROOT}/**"])
    ext = _series("||tau_h||, ||tau_e|| vs bounds", [f"{ent.TORQUE_ROOT}/**"])
    ctrl = _series("control torques (sent to the motors)", [
        ent.site_vector("master", "tau_cmd"), ent.site_vector("slave", "tau_cmd")])
    flags = _series("saturation and other flags", [ent.site_flags(s) for s in ent.SITES])
    return _panels(rrb.Tabs(
        rrb.Horizontal(
            rrb.Vertical(lyap, age, ext),
            rrb.Vertical(ctrl, flags, _events()),
            name="stability",
        ),
        _run_info(),
    ))


def network() -> rrb.Blueprint:
    cols = []
    for d in ent.DIRECTIONS:
        cols.append(rrb.Vertical(
            _series(f"added delay {d} [s]", [ent.net_added_delay(d), ent.net_lateness(d)]),
            rrb.BarChartView(origin=ent.net_histogram(d), name=f"delay histogram {d} [ms]"),
            _series(f"counts {d}", [ent.net_counts(d)]),
            name=d,
        ))
    age = _series("age at use vs dbar (what the proof sees)", [f"{ent.DELAY_ROOT}/**"])
    return _panels(rrb.Tabs(
        rrb.Vertical(rrb.Horizontal(*cols), age, row_shares=[3, 1], name="network"),
        _run_info(),
    ))


def timing() -> rrb.Blueprint:
    per = [_series(f"{s} tick period vs dt [s]",
                   [ent.timing_period(s), ent.timing_nominal(s)]) for s in ent.SITES]
    flags = _series("overruns (and other flags)", [ent.site_flags(s) for s in ent.SITES])
    return _panels(rrb.Tabs(
        rrb.Vertical(*per, flags, name="timing"),
        _run_info(),
    ))


def passivity() -> rrb.Blueprint:
    """TDPA (docs/theory.md, section TDPA): the controller's own columns per site."""
    def cols(name: str) -> list[str]:
        return [ent.site_controller(s, name) for s in ent.SITES]

    energy = _series("observed energy W per port [J] (>= 0 where the PC limit did not bind)",
                     cols("E_obs_J"))
    damping = _series("passivity controller damping alpha [N m s/rad]", cols("pc_damping_nms"))
    diss = _series("energy dissipated by the PC [J]", cols("pc_dissipated_J"))
    flows = _series("input energy counted (E_in) and received in use (E_rx) [J]",
                    cols("E_in_J") + cols("E_rx_J"))
    limited = _series("PC limit bound (1)", cols("pc_limited"))
    positions = _series("positions q", [ent.site_vector("master", "q"),
                                        ent.site_vector("slave", "q")])
    return _panels(rrb.Tabs(
        rrb.Horizontal(
            rrb.Vertical(energy, damping, limited),
            rrb.Vertical(positions, diss, flows),
            name="passivity",
        ),
        _run_info(),
    ))


def wave() -> rrb.Blueprint:
    """Wave variables (docs/theory.md, section 11): the controller's own columns per site."""
    def cols(name: str) -> list[str]:
        return [ent.site_controller(s, name) for s in ent.SITES]

    port = _series("energy into the channel per port E_port [J] (master + slave >= 0)",
                   cols("E_port_J"))
    reserve = _series("receive reserve E_recv - L [J]", cols("E_reserve_J"))
    limited = _series("joints clipped by the energy limit", cols("limited"))
    lag = _series("rebuild lag sqrt(sum 2/b (W_recv - W_out)^2) [rad]", cols("lag_rad"))
    positions = _series("positions q", [ent.site_vector("master", "q"),
                                        ent.site_vector("slave", "q")])
    return _panels(rrb.Tabs(
        rrb.Horizontal(
            rrb.Vertical(port, reserve, limited),
            rrb.Vertical(positions, lag),
            name="wave",
        ),
        _run_info(),
    ))


DASHBOARDS: dict[str, Callable[[], rrb.Blueprint]] = {
    "tracking": tracking,
    "stability": stability,
    "network": network,
    "timing": timing,
    "passivity": passivity,
    "wave": wave,
}
DEFAULT = ent.DEFAULT_DASHBOARD
# teleop replay knows the names from teleop.recording.entities (it does not import this package)
assert tuple(DASHBOARDS) == ent.DASHBOARD_NAMES, \
    "keep teleop.recording.entities.DASHBOARD_NAMES in step"
