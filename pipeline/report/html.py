"""Self-contained ``report.html``: plotly.js inlined once, figures as JSON, PNGs as base64.

The page opens offline (no network request at all). Layout in CSS pixels is fixed so that a
headless screenshot at 1200x900 shows the 3-D view (left) and the histogram (right) at the
positions below; the tests use these constants.
"""

from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path

import numpy as np

HEADER_PX = 56
"""Height of the title bar."""
VIEW3D_BOX = (0, HEADER_PX, 720, HEADER_PX + 620)
"""(left, top, right, bottom) of the 3-D view in CSS pixels."""
HIST_BOX = (730, HEADER_PX, 1190, HEADER_PX + 300)
"""(left, top, right, bottom) of the histogram in CSS pixels."""

_CSS = f"""
body {{ margin: 0; font-family: Helvetica, Arial, sans-serif; font-size: 13px; color: #222; background: #fff; }}
header {{ height: {HEADER_PX}px; box-sizing: border-box; padding: 8px 12px; background: #2d3e50; color: #fff;
          overflow: hidden; }}
header.alert {{ background: #b00020; }}
header h1 {{ font-size: 18px; margin: 0; }} header p {{ margin: 2px 0 0; font-size: 12px; opacity: .85; }}
#top {{ display: flex; width: 1200px; }}
#view3d {{ width: 720px; height: 620px; flex: none; }}
#side {{ width: 470px; margin-left: 10px; flex: none; }}
#hist {{ width: 460px; height: 300px; }}
section {{ padding: 6px 12px; max-width: 1180px; }}
table {{ border-collapse: collapse; font-size: 12px; }}
td, th {{ border-bottom: 1px solid #ddd; padding: 2px 8px; text-align: left; vertical-align: top; }}
td.num {{ text-align: right; font-variant-numeric: tabular-nums; }}
.gallery img {{ width: 280px; margin: 4px; border: 1px solid #ccc; }}
.note {{ color: #555; font-size: 12px; }}
"""


def _fmt(v) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if not math.isfinite(v):
            return str(v)
        return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.6g}"
    if isinstance(v, (list, tuple)) and len(v) <= 4 and all(isinstance(x, (int, float)) for x in v):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    s = json.dumps(v, default=str) if not isinstance(v, str) else v
    return s if len(s) < 300 else s[:297] + "..."


def _num_class(v) -> str:
    """The attribute that right-aligns a table cell holding a number (not a bool)."""
    return ' class="num"' if isinstance(v, (int, float)) and not isinstance(v, bool) else ""


def metrics_table(metrics: dict, skip: tuple[str, ...] = ()) -> str:
    """Nested dict -> two-column HTML table (keys joined with '.')."""
    rows = []

    def walk(prefix, d):
        for k, v in d.items():
            if k in skip and not prefix:
                continue
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                walk(key + ".", v)
            else:
                rows.append(f"<tr><td>{html.escape(key)}</td><td{_num_class(v)}>{html.escape(_fmt(v))}</td></tr>")

    walk("", metrics)
    return "<table>" + "".join(rows) + "</table>"


def table(header: list[str], rows: list[list], colors: list[str | None] | None = None) -> str:
    """HTML table of ``rows`` (values formatted like the metrics); ``colors``: a swatch per row."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in ([""] if colors else []) + header)
    out = [f"<table><tr>{head}</tr>"]
    for i, r in enumerate(rows):
        cells = []
        if colors:
            c = colors[i]
            cells.append(f"<td><span style='display:inline-block;width:12px;height:12px;background:{c}'></span></td>"
                         if c else "<td></td>")
        for v in r:
            cells.append(f"<td{_num_class(v)}>{'' if v is None else html.escape(_fmt(v))}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    return "".join(out) + "</table>"


def _png_tag(path: Path, caption: str) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return (f'<figure style="display:inline-block;margin:0;vertical-align:top"><img src="data:image/png;base64,{data}" '
            f'alt="{html.escape(caption)}"><figcaption class="note">{html.escape(caption)}</figcaption></figure>')


def _div(fig, div_id: str, width: int, height: int) -> str:
    return fig.to_html(
        full_html=False, include_plotlyjs=False, div_id=div_id, default_width=f"{width}px",
        default_height=f"{height}px", config={"displaylogo": False, "responsive": False},
    )


def _xyz(p: np.ndarray) -> dict:
    """Plotly's x, y, z arguments of the points ``p`` (N, 3)."""
    return dict(x=p[:, 0], y=p[:, 1], z=p[:, 2])


def _mesh_xyz_ijk(m: dict) -> dict:
    """Plotly Mesh3d's x, y, z, i, j, k arguments of ``m["vertices"]`` and ``m["faces"]`` (float32, int32)."""
    v, f = np.asarray(m["vertices"], np.float32), np.asarray(m["faces"], np.int32)
    return dict(**_xyz(v), i=f[:, 0], j=f[:, 1], k=f[:, 2])


def _rgb_strings(colors) -> list[str]:
    """``rgb(r,g,b)`` strings of (N, 3) 0-255 colours."""
    return [f"rgb({r},{g},{b})" for r, g, b in np.asarray(colors, int)]


def _colorbar(label: str, *, y: float) -> dict:
    """A colour bar titled ``label`` at the right edge, centred at height ``y`` (CT below, cloud above)."""
    return dict(title=dict(text=label, side="right"), x=1.0, len=0.45, y=y, thickness=14)


def _ct_traces(mesh: dict) -> list:
    """The CT mesh coloured by ``values`` and, with ``alt_colors``, its hidden alternative colouring."""
    import plotly.graph_objects as go

    geometry = _mesh_xyz_ijk(mesh)
    lighting = dict(ambient=0.6, diffuse=0.6, specular=0.1)
    traces = [go.Mesh3d(
        **geometry,
        intensity=np.asarray(mesh["values"], np.float32), cmin=mesh["cmin"], cmax=mesh["cmax"],
        colorscale=mesh["colorscale"], opacity=0.55, name=mesh["label"], showlegend=True,
        colorbar=_colorbar(mesh["label"], y=0.25),
        flatshading=False, lighting=lighting, hoverinfo="skip",
    )]
    if mesh.get("alt_colors") is not None:
        traces.append(go.Mesh3d(
            **geometry, vertexcolor=_rgb_strings(mesh["alt_colors"]),
            opacity=0.55, name=mesh.get("alt_label", "CT (alternative colour)"), showlegend=True, visible=False,
            lighting=lighting, hoverinfo="skip",
        ))
    return traces


def _surface_trace(surface: dict, *, with_ct: bool):
    """The reconstructed surface by ``values``, ``colors`` or one colour; behind a legend click ``with_ct``."""
    import plotly.graph_objects as go

    if surface.get("values") is not None:
        kw = dict(intensity=np.asarray(surface["values"], np.float32), cmin=surface["cmin"], cmax=surface["cmax"],
                  colorscale=surface["colorscale"], showscale=False)
    elif surface.get("colors") is not None:
        kw = dict(vertexcolor=_rgb_strings(surface["colors"]))
    else:
        kw = dict(color="#c8b4a0")
    return go.Mesh3d(**_mesh_xyz_ijk(surface), name=surface.get("label", "surface"), showlegend=True,
                     visible="legendonly" if with_ct else True, hoverinfo="skip", **kw)


def _cloud_trace(cloud: dict, *, hidden: bool):
    """The cloud's markers by ``values`` (with a colour bar and hover values) or by ``colors``."""
    import plotly.graph_objects as go

    p = np.asarray(cloud["points"], np.float32)
    if cloud.get("values") is not None:
        marker = dict(size=2, color=np.asarray(cloud["values"], np.float32), cmin=cloud["cmin"], cmax=cloud["cmax"],
                      colorscale=cloud["colorscale"], colorbar=_colorbar(cloud["label"], y=0.75))
        hover = dict(hovertemplate=f"{cloud['label']}: %{{marker.color:.3f}}<extra></extra>")
    else:
        marker = dict(size=2, color=_rgb_strings(cloud["colors"]))
        hover = dict(hoverinfo="skip")
    return go.Scatter3d(**_xyz(p), mode="markers", marker=marker, name=cloud.get("name", "cloud"),
                        visible="legendonly" if hidden else True, **hover)


def _fragment_traces(fragments: list[dict]) -> list:
    """Per SfM fragment: its points in its colour and its camera path, dashed in the same colour."""
    import plotly.graph_objects as go

    traces = []
    for fr in fragments:
        p = np.asarray(fr["points"], np.float32).reshape(-1, 3)
        traces.append(go.Scatter3d(**_xyz(p), mode="markers", name=fr["name"],
                                   marker=dict(size=2, color=fr["color"]), hoverinfo="name"))
        c = fr.get("centres")
        if c is not None and len(c):
            c = np.asarray(c, np.float32)
            traces.append(go.Scatter3d(**_xyz(c), mode="lines", showlegend=False,
                                       name=f"{fr['name']}: camera path", hoverinfo="name",
                                       line=dict(color=fr["color"], width=4, dash="dash")))
    return traces


def _path_trace(path: dict):
    """The camera path: camera centres as an orange line with markers, image names on hover."""
    import plotly.graph_objects as go

    c = np.asarray(path["centres"], np.float32)
    return go.Scatter3d(**_xyz(c), mode="lines+markers", name="camera path",
                        line=dict(color="#ff7f0e", width=5), marker=dict(size=3, color="#ff7f0e"),
                        text=list(path.get("names", [])), hoverinfo="text")


def _ct_menus(mesh_idx: int, alt_idx: int | None) -> list[dict]:
    """Buttons for the CT opacity and, with an alternative colouring, for switching to it."""
    both = [mesh_idx] if alt_idx is None else [mesh_idx, alt_idx]
    menus = [dict(type="buttons", direction="right", x=0.0, y=1.0, xanchor="left", yanchor="top",
                  pad=dict(l=4, t=4), buttons=[
                      dict(label=lab, method="restyle", args=[{"opacity": op}, both])
                      for lab, op in (("CT translucent", 0.55), ("CT opaque", 1.0), ("CT faint", 0.15))])]
    if alt_idx is not None:
        menus.append(dict(type="buttons", direction="right", x=0.0, y=0.93, xanchor="left", yanchor="top",
                          pad=dict(l=4, t=4), buttons=[
                              dict(label="CT: coverage", method="restyle",
                                   args=[{"visible": [True, False]}, [mesh_idx, alt_idx]]),
                              dict(label="CT: signed error", method="restyle",
                                   args=[{"visible": [False, True]}, [mesh_idx, alt_idx]])]))
    return menus


def _set_frame(fig, frame) -> None:
    """Fix the scene's axis ranges to ``frame`` = (lo, hi), with the aspect ratio of its box."""
    lo, hi = (np.asarray(a, np.float64) for a in frame[:2])
    size = hi - lo
    fig.update_layout(scene=dict(
        xaxis_range=[float(lo[0]), float(hi[0])], yaxis_range=[float(lo[1]), float(hi[1])],
        zaxis_range=[float(lo[2]), float(hi[2])], aspectmode="manual",
        aspectratio=dict(zip("xyz", (float(v) for v in size / size.max())))))


def figure_3d(*, mesh=None, cloud=None, surface=None, path=None, title_units: str = "mm", frame=None,
              fragments=None):
    """Plotly 3-D figure.

    Args:
        mesh: dict(vertices, faces, values, cmin, cmax, colorscale, label) for the CT mesh, optionally
            ``alt_colors`` (N,3) uint8 and ``alt_label``: a second colouring (e.g. the signed error)
            that buttons switch to.
        cloud: dict(points, values|None, colors|None, cmin, cmax, colorscale, label).
        surface: dict(vertices, faces, values|None, colors|None, ...) shown as a toggleable trace.
        path: dict(centres (K,3), names list[str]).
        frame: (lo (3,), hi (3,)) axis ranges (see :func:`pipeline.report.stats.robust_frame`); None: all the data.
        fragments: list of dict(points (N,3), color '#rrggbb', name, centres (K,3) or None): one
            trace per SfM fragment in its own colour (and its camera path, dashed, same colour).
            With fragments the ``cloud`` trace starts hidden (a legend click shows it).
    """
    import plotly.graph_objects as go

    traces = _ct_traces(mesh) if mesh is not None else []  # the CT first: the menus address traces 0 and 1
    if surface is not None:
        traces.append(_surface_trace(surface, with_ct=mesh is not None))
    if cloud is not None and len(cloud["points"]):
        traces.append(_cloud_trace(cloud, hidden=bool(fragments)))
    traces += _fragment_traces(fragments or [])
    if path is not None and len(path["centres"]):
        traces.append(_path_trace(path))
    fig = go.Figure(traces)
    menus = _ct_menus(0, 1 if mesh.get("alt_colors") is not None else None) if mesh is not None else []
    fig.update_layout(
        margin=dict(l=0, r=0, t=30, b=0), paper_bgcolor="white", updatemenus=menus,
        legend=dict(x=0.0, y=0.0, xanchor="left", yanchor="bottom", bgcolor="rgba(255,255,255,0.7)"),
        scene=dict(aspectmode="data", xaxis_title=f"x ({title_units})", yaxis_title=f"y ({title_units})",
                   zaxis_title=f"z ({title_units})"),
    )
    if frame is not None:
        _set_frame(fig, frame)
    return fig


def figure_histogram(hist, *, xlabel: str, threshold: float | None = None, title: str = ""):
    """Plotly bar chart of a :class:`pipeline.report.stats.Histogram` (finite bins)."""
    import plotly.graph_objects as go

    lo, hi, c = hist.lo[1:-1], hist.hi[1:-1], hist.counts[1:-1]
    fig = go.Figure(go.Bar(x=0.5 * (lo + hi), y=c, width=(hi - lo), marker_color="#3b75af", name="points",
                           hovertemplate="%{x:.3f}: %{y}<extra></extra>"))
    shapes = []
    if threshold is not None:
        shapes = [dict(type="line", x0=t, x1=t, y0=0, y1=1, yref="paper", line=dict(color="#d62728", dash="dash"))
                  for t in (-threshold, threshold)]
    fig.update_layout(
        title=dict(text=f"{title}<br><sup>below range {hist.counts[0]}, above range {hist.counts[-1]}</sup>",
                   font=dict(size=13)),
        margin=dict(l=50, r=10, t=50, b=40), xaxis_title=xlabel, yaxis_title="points", shapes=shapes, bargap=0,
        plot_bgcolor="#f4f4f4",
    )
    return fig


def figure_history(history: list[dict]):
    """(figure, height px) of every numeric key of the registration history; None when there are none."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    from pipeline.report.stats import history_series

    step, series, stages = history_series(history)
    if not series:
        return None
    fig = make_subplots(rows=len(series), cols=1, shared_xaxes=True, vertical_spacing=0.03)
    for r, (k, y) in enumerate(series.items(), start=1):
        fig.add_trace(go.Scatter(x=step, y=y, mode="lines+markers", name=k, marker=dict(size=3)), row=r, col=1)
        fig.update_yaxes(title_text=k, row=r, col=1, title_font=dict(size=10))
    for i, name in stages:
        fig.add_vline(x=i - 0.5, line=dict(color="#888", dash="dot", width=1))
        fig.add_annotation(x=i, y=1.0, yref="paper", text=name, showarrow=False, xanchor="left", yanchor="bottom",
                           font=dict(size=10))
    fig.update_xaxes(title_text="ICP step (all stages)", row=len(series), col=1)
    fig.update_layout(margin=dict(l=70, r=10, t=30, b=40), showlegend=False)
    return fig, 130 * len(series) + 90


def build_html(
    *,
    title: str,
    subtitle: str,
    fig3d,
    fighist,
    metrics: dict,
    main_keys: list[str],
    history=None,
    pngs: list[tuple[Path, str]] = (),
    notes: list[str] = (),
    extra: dict | None = None,
    alert: bool = False,
    sections: list[tuple[str, str]] = (),
) -> str:
    """The whole page as a string (plotly.js inlined in the head)."""
    from plotly.offline import get_plotlyjs

    main = {k: metrics[k] for k in main_keys if k in metrics}
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        f"<title>{html.escape(title)}</title><style>{_CSS}</style>",
        f"<script type='text/javascript'>{get_plotlyjs()}</script></head><body>",
        f"<header{' class=alert' if alert else ''}><h1>{html.escape(title)}</h1>"
        f"<p>{html.escape(subtitle)}</p></header>",
        "<div id='top'>", _div(fig3d, "view3d", 720, 620),
        "<div id='side'>", _div(fighist, "hist", 460, 300),
        "<h3>Summary</h3>", metrics_table(main), "</div></div>",
    ]
    for head, body in sections:  # (title, HTML made by this module, e.g. :func:`table`)
        parts += [f"<section><h3>{html.escape(head)}</h3>", body, "</section>"]
    if notes:
        parts.append("<section><h3>What was measured</h3><ul>" +
                     "".join(f"<li class='note'>{html.escape(n)}</li>" for n in notes) + "</ul></section>")
    if history is not None:
        fig, h = history
        parts += ["<section><h3>Registration history</h3>", _div(fig, "history", 900, h), "</section>"]
    if pngs:
        parts.append("<section><h3>Renderings</h3><div class='gallery'>" +
                     "".join(_png_tag(p, c) for p, c in pngs) + "</div></section>")
    if extra:
        parts += ["<section><h3>Further results</h3>", metrics_table(extra), "</section>"]
    parts += ["<section><h3>All metrics (metrics.json)</h3>", metrics_table(metrics), "</section>", "</body></html>"]
    return "\n".join(parts)
