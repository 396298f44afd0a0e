"""Draw docs/img/layers.png from the code: the layer table and the imports that the package actually has.

    .venv/bin/python docs/gen_layers.py

Layers are stacked bottom to top as in `tests/import_graph.py` (the one place the table lives). Each arrow is an
import edge between two subpackages, labelled with the number of distinct module-to-module imports behind it:
coloured by source on the left when allowed, red on the right when it breaks the table. Imports of the leaf modules (errors,
geo, plots) are listed inside each box instead of drawn. The edge set is stamped into the PNG's metadata, and
`tests/test_layers.py` fails when it no longer matches the code, so the picture cannot go stale silently.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "img" / "layers.png"


def _load_import_graph():
    name = "_swarmctl_import_graph"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "tests" / "import_graph.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def draw(root: Path = ROOT, out: Path = OUT) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyBboxPatch

    ig = _load_import_graph()
    edges = ig.build_graph(root).unit_edges()
    layers = ig.LAYERS
    leaves = list(ig.LEAF_IMPORTS)
    y = {name: 1.6 * i for i, name in enumerate(layers)}
    top = y[layers[-1]]
    leaf_y = {name: top * (i + 0.5) / len(leaves) for i, name in enumerate(leaves)}
    width, height, leaf_x = 3.0, 0.8, 6.5

    tab10 = matplotlib.colormaps["tab10"]
    palette = [tab10(i) for i in range(10) if i != 3]  # no red: red marks the violations
    fig, ax = plt.subplots(figsize=(11, 13))
    ax.set_aspect("equal")
    ax.axis("off")

    def box(x, yy, label, sub, colour, w=width):
        ax.add_patch(FancyBboxPatch((x - w / 2, yy - height / 2), w, height,
                                    boxstyle="round,pad=0.05", fc=colour, ec="#333333"))
        ax.text(x, yy + 0.12, label, ha="center", va="center", fontsize=12, weight="bold")
        if sub:
            ax.text(x, yy - 0.2, sub, ha="center", va="center", fontsize=7.5, color="#444444")

    def leaf_note(unit):
        used = [f"{t} {n}{'' if ig.check_edge(unit, t) is None else ' (FORBIDDEN)'}"
                for (s, t), n in sorted(edges.items()) if s == unit and t in ig.LEAF_IMPORTS]
        return "uses " + ", ".join(used) if used else ""

    for name in layers:
        box(0.0, y[name], f"{layers.index(name) + 1}. {name}", leaf_note(name), "#dbe8f6")
    for name in leaves:
        users = ig.LEAF_USERS[name]
        sub = "leaf; imported by " + ("anyone" if users is None else ", ".join(sorted(users)))
        note = leaf_note(name)
        box(leaf_x, leaf_y[name], name, sub + (f"; {note}" if note else ""), "#efefef", w=4.2)

    def arc(s, t, colour, side):
        # spread the ends along the box edge so that arrows sharing a box stay apart
        x = side * width / 2
        ys = y[s] - 0.3 * height * (layers.index(t) / len(layers) - 0.5)
        yt = y[t] + 0.6 * height * (layers.index(s) / len(layers) - 0.5)
        rad = 0.35
        ax.annotate("", xy=(x, yt), xytext=(x, ys),
                    arrowprops=dict(arrowstyle="-|>", color=colour, lw=1.2, shrinkA=0, shrinkB=2,
                                    connectionstyle=f"arc3,rad={rad}"))
        # midpoint of matplotlib's arc3 quadratic Bezier: mid + rad/2 * (dy, -dx)
        return x + 0.5 * rad * (yt - ys), (ys + yt) / 2

    for (s, t), n in sorted(edges.items()):
        if s not in y or t not in y:
            continue  # edges to or from leaves are listed in the boxes
        bad = ig.check_edge(s, t) is not None
        colour = "#c0392b" if bad else palette[layers.index(s) % len(palette)]
        mx, my = arc(s, t, colour, +1 if bad else -1)
        ax.text(mx, my, str(n), ha="center", va="center", fontsize=8, color=colour, weight="bold",
                bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none"))

    bad_count = sum(1 for s, t in edges if ig.check_edge(s, t) is not None)
    ax.set_title("swarmctl layers, bottom to top: a layer imports only layers below it\n"
                 f"arrows: imports the code has (number of module pairs), coloured by importer; "
                 f"red, right: against the table ({bad_count})",
                 fontsize=11)
    ax.set_xlim(-8.5, leaf_x + 2.6)
    ax.set_ylim(-1.0, top + 1.0)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight", metadata={ig.PNG_METADATA_KEY: ig.edge_stamp(edges)})
    plt.close(fig)
    return out


if __name__ == "__main__":
    print(draw().relative_to(ROOT))
