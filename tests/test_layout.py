"""Module dependencies run downwards: common/ never imports the algorithm's own modules (as in sb3-contrib)."""

import ast
from pathlib import Path

import sb3_qprop
from sb3_qprop.common import critic
from sb3_qprop.qprop import policies
from sb3_qprop.qprop import qprop as qprop_module

COMMON = Path(sb3_qprop.__file__).parent / "common"


def _imported_modules(path: Path) -> set[str]:
    modules = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            modules.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module is not None:
            modules.add(node.module)
    return modules


def test_common_does_not_import_the_algorithm():
    paths = sorted(COMMON.glob("*.py"))
    assert paths
    for path in paths:
        upward = {
            name
            for name in _imported_modules(path)
            if name.startswith("sb3_qprop.") and not name.startswith("sb3_qprop.common")
        }
        assert not upward, f"{path.name} imports {upward}"


def test_no_back_compat_re_exports():
    """QNetwork and critic_update live in common/critic.py only (no shims in a 0.x package)."""
    assert "QNetwork" not in policies.__all__ and not hasattr(qprop_module, "critic_update")
    assert critic.QNetwork.__module__ == "sb3_qprop.common.critic"


def test_comments_cite_files_in_the_repository():
    """Comments point at the README or docs/, not at design notes that the repository does not hold."""
    for path in sorted(Path(sb3_qprop.__file__).parent.rglob("*.py")):
        assert "DESIGN note" not in path.read_text(), path
