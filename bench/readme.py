"""The README's generated benchmark block: rewriting it, and the ``edge-bench readme`` command.

The block sits between :data:`BEGIN` and :data:`END` in a README; :func:`replace_block` swaps its
content in a text and :func:`update_readme` rewrites a file atomically (nothing changes on an
error, and a README without both markers is an error). :func:`run` (``edge-bench readme``, options
:class:`~bench.options.ReadmeOptions`) renders every machine's results folder
(:func:`bench.report.readme_section`, newest run first) into that block, then refreshes the other
generated blocks of the README and the project's docs (:mod:`bench.blocks`: the demo bundle's
ladder, demo and jitter runs).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from bench.options import ReadmeOptions
from earlap.atomic import atomic_write_text
from earlap.errors import OptionError, UserError

__all__ = ["BEGIN", "END", "replace_block", "update_readme", "default_results_dir", "run"]

BEGIN = "<!-- bench:begin -->"
END = "<!-- bench:end -->"


def replace_block(text: str, block: str, where: str = "README.md") -> str:
    """``text`` with everything between the bench markers replaced by ``block``."""
    from bench.blocks import replace_named_block

    return replace_named_block(text, "bench", block, where)


def update_readme(readme: str | os.PathLike, block: str) -> None:
    """Rewrite the marked block of ``readme`` atomically (nothing changes on an error)."""
    p = Path(readme)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise OptionError("{readme} {path}: no such file", "readme", path=p) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise OptionError("{readme} {path}: cannot read it ({why})", "readme", path=p, why=exc) from None
    new = replace_block(text, block, str(p))
    if new != text:
        atomic_write_text(p, new)


def default_results_dir() -> Path:
    """``bench/results/<this machine's id>``: where ``edge-bench run`` writes by default."""
    from bench.machine import machine_info

    return Path(__file__).resolve().parent / "results" / machine_info()["machine_id"]


def run(opts: ReadmeOptions) -> int:
    """Rewrite the README's generated blocks: the benchmarks (from ``opts.results``, default every
    machine's results folder; left as they are when there are none), the demo bundle's ladder and
    every machine's demo and jitter runs (bench.blocks); with no ``opts.readme``, the docs' blocks too."""
    from bench.blocks import readme_blocks, update_blocks
    from bench.report import readme_section

    readme = opts.readme or Path(__file__).resolve().parents[1] / "README.md"
    if opts.results is not None:  # ReadmeOptions checked it has a results.json
        dirs = [opts.results]
    else:  # every machine's full run, newest first: the README states its figures per machine
        dirs = [p.parent for p in sorted(default_results_dir().parent.glob("*/results.json"))]
    sections = []
    for d in dirs:
        rj = d / "results.json"
        try:
            results = json.loads(rj.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise UserError(f"{rj}: not readable JSON ({exc}); rerun 'edge-bench run'") from None
        sections.append((results.get("created_utc", ""), readme_section(results, d, readme.parent)))
    if sections:
        sections.sort(key=lambda t: t[0], reverse=True)
        update_readme(readme, "\n".join(text for _, text in sections))
        print(f"updated the bench block of {readme} from {len(sections)} machine(s)")
    else:
        print(f"no benchmark results under {default_results_dir().parent}: the bench block is left as it is")
    if not readme.is_file():
        raise OptionError("{readme} {path}: no such file", "readme", path=readme)
    changed = update_blocks(readme, readme_blocks(readme))
    print(f"{'updated' if changed else 'checked'} the ladder and demo blocks of {readme}")
    if opts.readme is None:  # the project's own docs too (a --readme elsewhere is another tree's)
        from bench.blocks import DOCS_BLOCKS, ROOT

        for rel, blocks in DOCS_BLOCKS.items():
            changed = update_blocks(ROOT / rel, blocks())
            print(f"{'updated' if changed else 'checked'} the generated blocks of {rel}")
    return 0
