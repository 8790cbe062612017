"""Every file or directory of this repository that the code, the docs or the deploy files name exists
(a module moved without its mentions would leave readers looking for a file that is not there)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: paths inside the repository, as written in text: `pi2_dist/learner/verify.py`, docs/protocol.md, ...
PATH = re.compile(r"(?<![\w./-])((?:pi2_dist|tasks|tests|docs|deploy|scripts|\.ci)/[\w./@-]*\w)")
#: a placeholder segment (deploy/zenoh/ROLE-secure.json5 stands for one file per role)
PLACEHOLDER = re.compile(r"(^|/)[A-Z]{3,}(?=[-./]|$)")
#: made when the product runs (certificates, a lab's configs) or names that are not paths
MADE = ("deploy/secrets", "deploy/lab", "deploy/pi2-")
#: dotted names that are not modules: the entry-point group tasks register in
NOT_MODULES = {"pi2_dist.tasks"}
#: lines that name another project's files
OTHER_PROJECT = re.compile(r"rmw_zenoh|rosbags|ros2/")
#: dotted names of the package: pi2_dist.learner.verify.Verifier, python -m pi2_dist.cli, ...
MODULE = re.compile(r"(?<![\w.])(pi2_dist(?:\.\w+)+)")
TEXT = (".py", ".md", ".toml", ".sh", ".json5", ".yml", ".yaml", ".service", ".txt", "Makefile", "run")


def _files() -> list[str]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [f for f in out.split() if f.endswith(TEXT) and f != "tests/test_repo_references.py"]


def dangling(root: Path, files: list[str]) -> dict[str, list[str]]:
    """Named paths that do not exist, each with the files that name it."""
    bad: dict[str, list[str]] = {}
    for f in files:
        try:
            text = (root / f).read_text()
        except (OSError, UnicodeDecodeError):
            continue
        for line in text.splitlines():
            if OTHER_PROJECT.search(line):
                continue
            for m in PATH.finditer(line):
                p = m.group(1).rstrip(".")
                if p.startswith(MADE) or "*" in p or PLACEHOLDER.search(p):
                    continue
                if not (root / p).exists() and not (root / (p + ".py")).exists():
                    bad.setdefault(p, []).append(f)
            for m in MODULE.finditer(line):
                if m.group(1) not in NOT_MODULES and not _module_prefix_exists(root, m.group(1).split(".")):
                    bad.setdefault(m.group(1), []).append(f)
    return bad


def _module_prefix_exists(root: Path, parts: list[str]) -> bool:
    """``pi2_dist.a.b.c``: ``pi2_dist/a`` is a module or package, and each further part is a module of it
    until one is not (the rest are names inside that module)."""
    here = root / parts[0]
    for k, part in enumerate(parts[1:]):
        if (here / part).is_dir():
            here = here / part
        elif (here / (part + ".py")).is_file():
            return True
        else:
            return k > 0  # an attribute of the package reached so far; pi2_dist.<missing> is not
    return True


def test_every_repository_path_named_in_the_repository_exists():
    files = _files()
    assert len(files) > 100, len(files)
    bad = dangling(ROOT, files)
    assert not bad, bad


def test_a_moved_module_is_found(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "pi2_dist" / "core").mkdir(parents=True)
    (tmp_path / "pi2_dist" / "core" / "pi2.py").write_text("")
    (tmp_path / "docs" / "a.md").write_text("see `pi2_dist/service/codec.py` and docs/a.md, pi2_dist.core.pi2.update,\n"
                                            "pi2_dist.service.codec.decode\n")
    assert dangling(tmp_path, ["docs/a.md"]) == {"pi2_dist/service/codec.py": ["docs/a.md"],
                                                 "pi2_dist.service.codec.decode": ["docs/a.md"]}
