"""The one-way structure: every module's imports (read with ast) point down the layers, never up or in a cycle.

    mtil/nn  ->  the core (mtil/*.py, mtil/envs, mtil/lifelong)  ->  datamodules/, callbacks/  ->  mtil/verbs  ->  mtil/cli.py

datamodules/ and callbacks/ share a layer and never import each other; mtil/nn never imports Lightning.
"""

from __future__ import annotations

import ast
import pickle
from pathlib import Path

import pytest
import yaml

from conftest import REPO

PACKAGES = ("mtil", "datamodules", "callbacks")
LAYERS = {"nn": 0, "core": 1, "datamodules": 2, "callbacks": 2, "verbs": 3, "cli": 4}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def unit(module: str) -> str:
    """The layer unit a module belongs to."""
    top, _, rest = module.partition(".")
    if top in ("datamodules", "callbacks"):
        return top
    if rest.startswith("nn"):
        return "nn"
    if rest.startswith("verbs"):
        return "verbs"
    if rest in ("cli", "__main__"):
        return "cli"
    return "core"


def project_imports() -> dict[str, set[str]]:
    """module -> the project modules it imports (at any depth: imports inside functions count too)."""
    files = [p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")]
    names = {module_name(p) for p in files}
    graph: dict[str, set[str]] = {}
    for path in files:
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            for t in targets:
                if t in names:
                    found.add(t)
        found.discard(module_name(path))
        graph[module_name(path)] = found
    return graph


def cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph as a path, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state and (found := visit(m)):
                return found
        state[n] = 2
        stack.pop()
        return None

    for n in sorted(graph):
        if n not in state and (found := visit(n)):
            return found
    return None


def test_imports_point_down_the_layers():
    graph = project_imports()
    assert len(graph) > 40, "the scan found too few modules"
    upward = [f"{a} ({unit(a)}) imports {b} ({unit(b)})" for a, deps in graph.items() for b in deps
              if LAYERS[unit(b)] > LAYERS[unit(a)] or {unit(a), unit(b)} == {"datamodules", "callbacks"}]
    assert not upward, "\n".join(sorted(upward))


def test_no_cycle_between_files_or_layer_units():
    graph = project_imports()
    assert cycle(graph) is None, cycle(graph)
    units = {}
    for a, deps in graph.items():
        units.setdefault(unit(a), set()).update(unit(b) for b in deps if unit(b) != unit(a))
    assert cycle(units) is None, cycle(units)


def test_nn_never_imports_lightning():
    offenders = []
    for path in (REPO / "mtil" / "nn").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            mods = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            offenders += [f"{path.name}: {m}" for m in mods if m.split(".")[0] in ("lightning", "pytorch_lightning", "torchmetrics")]
    assert not offenders, offenders


def test_the_checker_sees_an_upward_import(tmp_path):
    """The scan is not vacuous: a core module importing a data module is an upward import."""
    assert LAYERS[unit("mtil.module")] < LAYERS[unit("datamodules.base")]
    assert unit("mtil.verbs.evaluate") == "verbs" and unit("mtil.nn.ssd") == "nn" and unit("mtil.cli") == "cli"
    assert cycle({"a": {"b"}, "b": {"a"}}) == ["a", "b", "a"] and cycle({"a": {"b"}, "b": set()}) is None


def test_rollouts_and_training_module_do_not_name_the_mtil_policy():
    for rel in ("mtil/rollout.py", "callbacks/rollout.py"):
        assert "MTILPolicy" not in (REPO / rel).read_text().replace("``MTILPolicy``", ""), rel
    tree = ast.parse((REPO / "mtil" / "module.py").read_text())
    base = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "PolicyModule")
    assert "MTILPolicy" not in {n.id for n in ast.walk(base) if isinstance(n, ast.Name)}


def print_config(capsys, verb_main, argv: list[str]) -> dict:
    with pytest.raises(SystemExit) as info:
        verb_main(argv)
    assert info.value.code in (0, None), info.value.code
    return yaml.safe_load(capsys.readouterr().out)


def test_print_config_of_every_verb_gives_the_same_model_and_data(workdir, capsys):
    from mtil.cli import main
    from mtil.verbs import evaluate, export_lerobot, export_shards, lifelong

    args = ["--config", str(REPO / "conf" / "memory.yaml"), "--model.backbone.d_model", "48", "--data.init_args.delay", "7",
            "--print_config"]
    fit = print_config(capsys, main, ["fit", *args])
    assert fit["model"]["class_path"] == "mtil.module.MTILModule"
    assert fit["model"]["init_args"]["backbone"]["d_model"] == 48 and fit["data"]["init_args"]["delay"] == 7
    for verb_main in (evaluate.main, export_shards.main, export_lerobot.main, lifelong.main):
        got = print_config(capsys, verb_main, args)
        assert got["model"] == fit["model"] and got["data"] == fit["data"], verb_main.__module__


def test_a_config_typo_in_a_project_verb_names_the_key(workdir):
    from mtil.verbs import export_shards

    with pytest.raises(SystemExit, match="delayy"):
        export_shards.main(["--config", str(REPO / "conf" / "memory.yaml"), "--data.init_args.delayy", "3", "--out", "x"])


def test_old_ssd_chunk_size_key_still_loads_with_a_deprecation_message():
    from mtil.nn import BackboneConfig

    with pytest.warns(DeprecationWarning, match="block_len"):
        cfg = BackboneConfig(d_model=16, d_state=8, headdim=8, chunk_size=24)
    assert cfg.block_len == 24 and cfg.chunk_size is None
    old = BackboneConfig(d_model=16, d_state=8, headdim=8)  # as pickled in a checkpoint written before the rename
    del old.__dict__["block_len"]
    old.__dict__["chunk_size"] = 24
    loaded = pickle.loads(pickle.dumps(old))
    assert loaded.block_len == 24 and loaded.chunk_size is None
