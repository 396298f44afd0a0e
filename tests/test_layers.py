"""The dependency direction, written and enforced (issue 9).

The layer table and the AST walker live in `tests/import_graph.py` (loaded by path: tests run in importlib mode);
`docs/gen_layers.py` draws `docs/img/layers.png` from the same table and the same walk. Every import counts:
module level, inside functions, under `if TYPE_CHECKING:`; relative imports are resolved.
"""

from __future__ import annotations

import importlib.util
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PNG = ROOT / "docs" / "img" / "layers.png"


def _load_import_graph():
    name = "_swarmctl_import_graph"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("import_graph.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


ig = _load_import_graph()


def write_tree(root: Path, files: dict[str, str]) -> Path:
    """A fake `swarmctl` package under `root`; every folder gets an `__init__.py` unless one is given."""
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text), encoding="utf-8")
        for parent in path.relative_to(root).parents:
            if parent != Path(".") and not (root / parent / "__init__.py").exists():
                (root / parent / "__init__.py").write_text("", encoding="utf-8")
    return root


# ---------------------------------------------------------------------------------------------- the real tree


def test_the_package_follows_the_layer_table() -> None:
    """All violations at once: upward imports, forbidden libraries, cycles between subpackages and modules."""
    found = ig.report(ig.all_violations(ROOT))
    if found:
        pytest.fail("swarmctl breaks the dependency direction (table: tests/import_graph.py, "
                    "picture: docs/img/layers.png)\n\n" + found, pytrace=False)


def test_the_layer_table_is_well_formed() -> None:
    assert len(set(ig.LAYERS)) == len(ig.LAYERS)
    assert not set(ig.LAYERS) & set(ig.LEAF_IMPORTS)
    assert set(ig.LEAF_USERS) == set(ig.LEAF_IMPORTS)
    assert set(ig.ROOT_MODULES.values()) <= set(ig.LAYERS) | set(ig.LEAF_IMPORTS)
    assert all(s in ig.LAYERS and t in ig.LAYERS for s, t in ig.FORBIDDEN_EDGES)
    on_disk = {p.parent.name for p in (ROOT / "swarmctl").glob("*/__init__.py")}
    assert on_disk <= set(ig.LAYERS), f"subpackages in no layer: {sorted(on_disk - set(ig.LAYERS))}"


def test_the_layer_diagram_is_drawn_from_the_current_code() -> None:
    from PIL import Image

    assert PNG.exists(), "docs/img/layers.png is missing: run .venv/bin/python docs/gen_layers.py"
    with Image.open(PNG) as image:
        stamped = image.text.get(ig.PNG_METADATA_KEY)
    current = ig.edge_stamp(ig.build_graph(ROOT).unit_edges())
    assert stamped == current, ("docs/img/layers.png shows another set of subpackage imports than the code has: "
                                "run .venv/bin/python docs/gen_layers.py")


# ---------------------------------------------------------------------------------------------- the checker can fail


def test_a_function_level_upward_import_and_the_cycles_it_closes_are_reported(tmp_path: Path) -> None:
    root = write_tree(tmp_path, {
        "swarmctl/learn/x.py": """\
            import numpy as np


            def export():
                from swarmctl.fly import policy
                return policy
            """,
        "swarmctl/fly/policy.py": """\
            from ..learn import x
            """,
    })
    found = ig.all_violations(root)

    assert found["imports against the layer direction"] == [
        "swarmctl/learn/x.py:5: swarmctl.learn.x -> swarmctl.fly.policy (learn -> fly): `fly` is above `learn`"]
    [units] = found["cycles between subpackages"]
    assert "fly -> learn -> fly" in units
    assert "learn -> fly at swarmctl/learn/x.py:5" in units and "fly -> learn at swarmctl/fly/policy.py:1" in units
    [modules] = found["cycles between modules"]
    assert "swarmctl.fly.policy -> swarmctl.learn.x -> swarmctl.fly.policy" in modules
    assert "swarmctl/learn/x.py:5" in modules
    assert found["forbidden third-party imports"] == []
    assert "swarmctl/learn/x.py:5" in ig.report(found)


def test_an_edge_the_order_allows_but_the_architecture_forbids_is_reported(tmp_path: Path) -> None:
    root = write_tree(tmp_path, {
        "swarmctl/vehicles/live.py": """\
            def publish(sink):
                from swarmctl.telemetry.eval_publish import publish_live_step
                return publish_live_step
            """,
        "swarmctl/telemetry/eval_publish.py": "X = 1\n",
    })
    [line] = ig.all_violations(root)["imports against the layer direction"]
    assert line.startswith("swarmctl/vehicles/live.py:2: swarmctl.vehicles.live -> swarmctl.telemetry.eval_publish")
    assert "`vehicles` never imports `telemetry`" in line


def test_a_cycle_inside_one_subpackage_is_reported(tmp_path: Path) -> None:
    root = write_tree(tmp_path, {
        "swarmctl/mission/models.py": "from swarmctl.mission.formations import resolve\n",
        "swarmctl/mission/formations.py": """\
            from typing import TYPE_CHECKING

            if TYPE_CHECKING:
                from .models import Mission
            """,
    })
    found = ig.all_violations(root)
    assert found["cycles between subpackages"] == [] and found["imports against the layer direction"] == []
    [cycle] = found["cycles between modules"]
    assert "swarmctl.mission.formations -> swarmctl.mission.models -> swarmctl.mission.formations" in cycle
    assert "swarmctl/mission/formations.py:4 [TYPE_CHECKING]" in cycle


def test_leaves_and_third_party_rules(tmp_path: Path) -> None:
    root = write_tree(tmp_path, {
        "swarmctl/errors.py": "",
        "swarmctl/geo.py": "from swarmctl.errors import MissionError\nfrom swarmctl import sim\n",
        "swarmctl/plots.py": "import swarmctl.errors\n",
        "swarmctl/fly/policy.py": "import torch\nfrom swarmctl import plots\n",
        "swarmctl/sim/dynamics.py": """\
            import importlib

            def link():
                import pymavlink.mavutil
                return importlib.import_module("mavsdk.system")
            """,
        "swarmctl/telemetry/mqtt.py": "import aiomqtt\n",
        "swarmctl/cli/monitor.py": "import aiomqtt\nfrom swarmctl import plots, geo\n",
        "swarmctl/vehicles/mavsdk_link.py": "from mavsdk import System\n",
        "swarmctl/extras/thing.py": "",
        "swarmctl/learn/farm.py": "import ray\n",
    })
    found = ig.all_violations(root)
    assert found["imports against the layer direction"] == [
        "swarmctl/extras/__init__.py: swarmctl.extras is in unit `extras`, which is in no layer: "
        "add it to tests/import_graph.py",
        "swarmctl/extras/thing.py: swarmctl.extras.thing is in unit `extras`, which is in no layer: "
        "add it to tests/import_graph.py",
        "swarmctl/fly/policy.py:2: swarmctl.fly.policy -> swarmctl.plots (fly -> plots): "
        "leaf `plots` may be imported only by cli, pipeline, sweep",
        "swarmctl/geo.py:2: swarmctl.geo -> swarmctl.sim (geo -> sim): leaf `geo` may import errors",
        "swarmctl/plots.py:1: swarmctl.plots -> swarmctl.errors (plots -> errors): "
        "leaf `plots` may import nothing from swarmctl",
    ]
    assert found["forbidden third-party imports"] == [
        "swarmctl/cli/monitor.py:1: swarmctl.cli.monitor imports aiomqtt: only telemetry/ talks MQTT",
        "swarmctl/fly/policy.py:1: swarmctl.fly.policy imports torch: the flight policy runs on numpy alone",
        "swarmctl/learn/farm.py:1: swarmctl.learn.farm imports ray: only sweep/ talks to Ray",
        "swarmctl/sim/dynamics.py:4: swarmctl.sim.dynamics imports pymavlink: "
        "sim, envs, learn, mission and safety are vehicle- and broker-free",
        "swarmctl/sim/dynamics.py:5: swarmctl.sim.dynamics imports mavsdk: only vehicles/mavsdk_link.py talks "
        "MAVSDK; sim, envs, learn, mission and safety are vehicle- and broker-free",
    ]


def test_a_tree_that_follows_the_table_passes(tmp_path: Path) -> None:
    root = write_tree(tmp_path, {
        "swarmctl/__init__.py": "",
        "swarmctl/__main__.py": "from swarmctl.cli.app import main\n",
        "swarmctl/errors.py": "",
        "swarmctl/geo.py": "from swarmctl.errors import MissionError\n",
        "swarmctl/plots.py": "import matplotlib\n",
        "swarmctl/mission/models.py": "from swarmctl.errors import MissionError\n",
        "swarmctl/sim/dynamics.py": "from ..mission import models\nfrom . import rewards\n",
        "swarmctl/sim/rewards.py": "import numpy\n",
        "swarmctl/vehicles/live.py": "from swarmctl.geo import enu\nfrom swarmctl.sim.dynamics import step\n",
        "swarmctl/cli/app.py": """\
            def main():
                from swarmctl import plots
                from swarmctl.vehicles import live
            """,
    })
    found = ig.all_violations(root)
    assert not any(found.values()), ig.report(found)
    edges = ig.build_graph(root).unit_edges()
    assert edges[("sim", "mission")] == 1 and edges[("cli", "vehicles")] == 1 and ("sim", "sim") not in edges


@pytest.mark.parametrize(("module", "statement", "target"), [
    ("swarmctl/sim/dynamics.py", "from . import rewards", "swarmctl.sim.rewards"),
    ("swarmctl/sim/dynamics.py", "from .rewards import reward", "swarmctl.sim.rewards"),
    ("swarmctl/sim/dynamics.py", "from .. import errors", "swarmctl.errors"),
    ("swarmctl/sim/dynamics.py", "from ..mission.models import Mission", "swarmctl.mission.models"),
    ("swarmctl/sim/__init__.py", "from .rewards import reward", "swarmctl.sim.rewards"),
    ("swarmctl/sim/__init__.py", "from . import rewards", "swarmctl.sim.rewards"),
    ("swarmctl/sim/dynamics.py", "import swarmctl.mission.models as m", "swarmctl.mission.models"),
    ("swarmctl/sim/dynamics.py", "from swarmctl.mission import Mission", "swarmctl.mission"),
])
def test_relative_imports_are_resolved(tmp_path: Path, module: str, statement: str, target: str) -> None:
    root = write_tree(tmp_path, {
        "swarmctl/errors.py": "", "swarmctl/sim/rewards.py": "", "swarmctl/mission/models.py": "",
        module: statement + "\n",
    })
    name = module.removesuffix(".py").removesuffix("/__init__").replace("/", ".")
    assert [i.target for i in ig.build_graph(root).imports if i.source == name] == [target]
