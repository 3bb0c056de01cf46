"""parameter_docs: write (or ``--check``) the parameter tables of ``docs/*.md`` from the nodes' Specs.

Each table sits between ``<!-- parameters of NODE ... -->`` and ``<!-- end of the parameters of NODE -->``
in its docs page; it is generated (walker_dynamics.parameters.markdown_table), never edited by hand.
Exit codes: 0 (written, or up to date), 1 (``--check``: a table is out of date).
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Any, Sequence

from walker_dynamics.exit_codes import EXIT_FAILED, EXIT_OK
from walker_dynamics.parameters import Spec, markdown_table

DOCS = Path(__file__).resolve().parents[2] / 'docs'
"""The source tree's docs folder."""


def tables() -> dict[str, tuple[str, Sequence[Spec], dict[str, Any]]]:
    """node -> (docs page, its Specs, the defaults shown for those without one)."""
    from walker_dynamics.interface.can_parameters import DRIVER_PARAMETERS, EMULATOR_PARAMETERS
    from walker_dynamics.interface.model_parameters import PARAMETERS, shipped_parameters
    return {'model_node': ('model_node.md', list(PARAMETERS.values()), shipped_parameters()[1]),
            'can_driver_node': ('can_driver.md', DRIVER_PARAMETERS, {}),
            'loadcell_emulator': ('can_driver.md', EMULATOR_PARAMETERS, {})}


def block(node: str, specs: Sequence[Spec], defaults: dict[str, Any]) -> str:
    """The generated block of ``node``'s table, markers included."""
    return (f'<!-- parameters of {node}: generated from its Specs by python -m walker_dynamics.tools.parameter_docs'
            f' -->\n{markdown_table(specs, defaults)}\n<!-- end of the parameters of {node} -->')


def updated(text: str, node: str, specs: Sequence[Spec], defaults: dict[str, Any]) -> str:
    """``text`` (a docs page) with ``node``'s block regenerated; ValueError when the page has no block."""
    name = re.escape(node)
    pattern = re.compile(rf'<!-- parameters of {name}:.*?<!-- end of the parameters of {name} -->', re.DOTALL)
    if not pattern.search(text):
        raise ValueError(f'no parameter table of {node} in the page')
    return pattern.sub(lambda _: block(node, specs, defaults), text)


def stale(write: bool) -> list[str]:
    """The pages whose tables differ from the Specs (written anew when ``write``)."""
    pages: dict[str, str] = {}
    for node, (page, specs, defaults) in tables().items():
        text = pages.get(page) or (DOCS / page).read_text(encoding='utf-8')
        pages[page] = updated(text, node, specs, defaults)
    out = [page for page, text in pages.items() if text != (DOCS / page).read_text(encoding='utf-8')]
    if write:
        for page in out:
            (DOCS / page).write_text(pages[page], encoding='utf-8')
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m walker_dynamics.tools.parameter_docs [--check]``."""
    parser = argparse.ArgumentParser(prog='parameter_docs', description=__doc__.splitlines()[0])
    parser.add_argument('--check', action='store_true', help='only report out-of-date tables (exit 1)')
    args = parser.parse_args(argv)
    pages = stale(write=not args.check)
    for page in pages:
        print(f'docs/{page}: parameter table {"out of date" if args.check else "written"}')
    return EXIT_FAILED if args.check and pages else EXIT_OK


if __name__ == '__main__':
    sys.exit(main())
