"""The package's layer graph, generated from the code (grimp, the graph import-linter checks).

    python experiments/architecture_graph.py            # print the Mermaid graph
    python experiments/architecture_graph.py --write    # refresh it in docs/architecture.md

One node per unit of the layer contract (pyproject.toml ``[tool.importlinter]``), top to bottom in
the contract's order; an edge A --> B when some module of A imports some module of B directly
(function-level imports included). ``tests/test_architecture.py`` checks that the committed
diagram is this one. The last line printed is one JSON object (units, edges).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "architecture.md"
START, END = "<!-- layer-graph:start (experiments/architecture_graph.py --write) -->", "<!-- layer-graph:end -->"


def layers() -> list[list[str]]:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"][0]
    return [[u.strip() for u in re.split(r"[|:]", layer)] for layer in cfg["layers"]]


def mermaid() -> tuple[str, list[tuple[str, str]]]:
    import grimp

    g = grimp.build_graph("covg_jax", cache_dir=None)
    units = [u for layer in layers() for u in layer]
    edges = [(a, b) for a in units for b in units
             if a != b and g.direct_import_exists(importer=a, imported=b, as_packages=True)]
    short = lambda u: u.removeprefix("covg_jax.")  # noqa: E731
    lines = ["```mermaid", "flowchart TD"]
    for i, layer in enumerate(layers()):
        lines.append(f"  subgraph L{i}[\" \"]")
        lines.append("    direction LR")
        for u in layer:
            lines.append(f"    {short(u)}[{short(u)}]")
        lines.append("  end")
    for a, b in edges:
        lines.append(f"  {short(a)} --> {short(b)}")
    lines.append("```")
    return "\n".join(lines), edges


def committed_block(text: str) -> str:
    return text.split(START, 1)[1].split(END, 1)[0].strip()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--write", action="store_true", help=f"replace the graph between the markers of {DOC.name}")
    args = ap.parse_args()
    block, edges = mermaid()
    if args.write:
        text = DOC.read_text()
        head, rest = text.split(START, 1)
        _, tail = rest.split(END, 1)
        DOC.write_text(f"{head}{START}\n{block}\n{END}{tail}")
        print(f"wrote {DOC}")
    else:
        print(block)
    print(json.dumps({"units": sum(len(x) for x in layers()), "edges": len(edges)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
