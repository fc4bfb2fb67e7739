"""The single-file design copies the actor and critic blocks between scripts on
purpose; this test keeps the copies identical so they cannot drift (CORL's
failure mode: four diverging copies of the same helper)."""

import ast
import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ["bc", "irmirl", "rmirl", "recoil", "ibc"]
# blocks shared verbatim: the classes and the module constants they read
SHARED = [
    "Actor",
    "Critic",
    "LOG_STD_MIN",
    "LOG_STD_MAX",
    "ACTION_EPS",
    "MEAN_BOUND",
]
# and the small pure helpers more than one script defines: their math is the same everywhere
SHARED += [
    "soft_value",
    "actor_loss",
    "alpha_loss",
    "LogAlpha",
    "hinge_gradient_penalty",
]
SHARED += ["reinforce_surrogate", "normalise_advantage"]


def blocks(script):
    """Source of each top-level class/assignment named in SHARED, from the file itself."""
    path = os.path.join(ROOT, f"{script}.py")  # script may also be "common"
    source = open(path).read()
    found = {}
    for node in ast.parse(source).body:
        names = []
        if isinstance(node, (ast.ClassDef, ast.FunctionDef)):
            names = [node.name]
        elif isinstance(node, ast.Assign):
            names = [t.id for t in node.targets if isinstance(t, ast.Name)]
            names += [
                e.id
                for t in node.targets
                if isinstance(t, ast.Tuple)
                for e in t.elts
                if isinstance(e, ast.Name)
            ]
        for name in names:
            if name in SHARED:
                found[name] = ast.get_source_segment(source, node)
    return found


PRESENT = [s for s in SCRIPTS if os.path.exists(os.path.join(ROOT, f"{s}.py"))]


@pytest.mark.parametrize("block", SHARED)
def test_shared_blocks_are_identical(block):
    copies = {s: blocks(s)[block] for s in PRESENT if block in blocks(s)}
    if len(copies) < 2:
        pytest.skip(f"{block} exists in fewer than two scripts yet")
    reference_script, reference = next(iter(copies.items()))
    for script, source in copies.items():
        assert source == reference, (
            f"{block} in {script}.py differs from {reference_script}.py; copy it verbatim"
        )


def test_every_script_has_an_actor():
    assert "bc" in PRESENT
    for s in PRESENT:
        assert "Actor" in blocks(s), f"{s}.py has no Actor block"


def test_the_critics_batched_layer_is_the_dynamics_ensembles_layer():
    """The critics' batched layer is common.EnsembleLinear itself (a script and common.py are
    what a copy takes), defined there once: no script holds a copy that could drift."""
    import importlib

    import common

    for s in PRESENT:
        assert "EnsembleLinear" not in blocks(s), f"{s}.py defines its own EnsembleLinear"
        module = importlib.import_module(s)
        if hasattr(module, "Critic"):
            critic = module.Critic(3, 2)
            assert all(isinstance(layer, common.EnsembleLinear) for layer in critic.layers), s


def test_every_break_of_the_mutation_tool_still_finds_its_source():
    """tools/break_losses.py breaks each loss term by replacing its exact source text; a term that
    was rewritten would silently stop being broken, and its row in the docs would lie."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "break_losses", os.path.join(ROOT, "tools", "break_losses.py")
    )
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    for script, breaks in tool.BREAKS.items():
        for name, old, new, *file in breaks:
            path = file[0] if file else tool.source_file(script)
            source = open(os.path.join(ROOT, path)).read()
            assert old in source, f"break '{name}': its source is no longer in {path}"
            assert old != new, f"break '{name}' changes nothing"


def test_transfer_sac_update_is_collect_trains_line_for_line():
    """tools/transfer.py copies the SAC update of tools/collect.py train (inline there, so not
    importable) between two marker comments; the copy stays the original, relative indentation
    included."""
    import textwrap

    lines = open(os.path.join(ROOT, "tools/transfer.py")).read().splitlines()
    start, end = (
        lines.index("    # ---- copied from tools/collect.py train"),
        lines.index("    # ---- end of the copy"),
    )
    copy = textwrap.dedent("\n".join(lines[start + 1 : end])).splitlines()
    assert len(copy) > 20
    original = open(os.path.join(ROOT, "tools/collect.py")).read().splitlines()
    first = [i for i, line in enumerate(original) if line.strip() == copy[0].strip()]
    assert len(first) == 1, f"the copy's first line {copy[0]!r} is not once in tools/collect.py"
    block = textwrap.dedent("\n".join(original[first[0] : first[0] + len(copy)])).splitlines()
    assert copy == block, (
        "tools/transfer.py's SAC update differs from tools/collect.py train's; copy it verbatim"
    )
