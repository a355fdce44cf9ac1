"""three.js for self-contained pages: ES modules inlined as data: URLs in an import map.

The modules come from npm (`three`, pinned in package.json / package-lock.json, installed by
`npm ci` in setup.sh) under the project's `node_modules/` (or `$FAPCLONE_NODE_MODULES`). A page
holds them as `data:text/javascript;base64,…` entries of a `<script type="importmap">`, each
relative import rewritten to the bare name of its entry (data: URLs have no folder to resolve
against), so the page needs no network and no server. three.js is MIT-licensed: its licence text
rides along in the page (a comment).
"""
from __future__ import annotations

import base64
import json
import os
import posixpath
import re
from pathlib import Path

from render.errors import FapcloneError

#: Entry modules (bare name → path under node_modules/three); their relative imports are followed.
ENTRIES = {
    "three": "build/three.module.js",
    "three/addons/loaders/GLTFLoader.js": "examples/jsm/loaders/GLTFLoader.js",
}
_IMPORT = re.compile(r"""(\bfrom\s*|\bimport\s*)(['"])(\.{1,2}/[^'"]+)\2""")
_HERE = Path(__file__).resolve().parent


def node_modules() -> Path:
    """The node_modules folder holding three.js ($FAPCLONE_NODE_MODULES, else the project root's)."""
    env = os.environ.get("FAPCLONE_NODE_MODULES")
    root = Path(env) if env else _HERE.parents[1] / "node_modules"
    if not (root / "three" / "package.json").is_file():
        raise FapcloneError(f"three.js is not installed in {root} (run `npm ci` in the project root, "
                            f"as setup.sh does, or set FAPCLONE_NODE_MODULES)")
    return root


def three_version() -> str:
    return json.loads((node_modules() / "three" / "package.json").read_text())["version"]


def _bare(rel: str) -> str:
    """Bare module name of a file under node_modules/three."""
    if rel == ENTRIES["three"]:
        return "three"
    if rel.startswith("examples/jsm/"):
        return "three/addons/" + rel[len("examples/jsm/"):]
    return "three/" + rel


def import_map(extra: dict[str, str] | None = None) -> dict[str, str]:
    """{bare name: data URL} of three.js, GLTFLoader and their imports, plus `extra` modules
    ({bare name: JavaScript source}, e.g. the viewer's own `fapclone/clone_view.js`)."""
    root = node_modules() / "three"
    out: dict[str, str] = {}
    todo = list(ENTRIES.values())
    while todo:
        rel = todo.pop()
        name = _bare(rel)
        if name in out:
            continue

        def rewrite(m, rel=rel):
            target = posixpath.normpath(posixpath.join(posixpath.dirname(rel), m.group(3)))
            todo.append(target)
            return f"{m.group(1)}{m.group(2)}{_bare(target)}{m.group(2)}"

        out[name] = _data_url(_IMPORT.sub(rewrite, (root / rel).read_text(encoding="utf-8")))
    for name, source in (extra or {}).items():
        out[name] = _data_url(source)
    return out


def _data_url(source: str) -> str:
    return "data:text/javascript;base64," + base64.b64encode(source.encode()).decode()


def module_source(name: str) -> str:
    """The JavaScript of one of the viewer's modules (`clone_view.js`: the CloneView class,
    `viewer.js`: the `fapclone view` page)."""
    return (_HERE / name).read_text(encoding="utf-8")


def head_html(extra: dict[str, str] | None = None) -> str:
    """`<script type="importmap">` with three.js, GLTFLoader, `fapclone/clone_view.js` and the
    `extra` modules ({bare name: source}), and the three.js licence as a comment."""
    lic = (node_modules() / "three" / "LICENSE").read_text(encoding="utf-8").replace("--", "- -")
    imports = import_map({"fapclone/clone_view.js": module_source("clone_view.js"), **(extra or {})})
    return (f"<!-- three.js {three_version()} (npm), inlined below under its licence:\n{lic}-->\n"
            f'<script type="importmap">{json.dumps({"imports": imports})}</script>\n')
