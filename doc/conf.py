"""Sphinx configuration for ``rosdoc2 build --package-path .``.

rosdoc2 copies this folder into its build folder (``docs`` is a link to the repository's ``docs/``, so
its pages and pictures come along), runs sphinx-apidoc on ``walker_dynamics`` and wraps this file in a
configuration of its own (autodoc, intersphinx, the ROS theme, the Markdown parser).
"""
import builtins
import re
import sys
from pathlib import Path

from sphinx.addnodes import pending_xref


def package_root() -> Path:
    """The repository's folder: rosdoc2's wrapping conf.py runs this file by its absolute path (plain
    sphinx-build runs it where it lies)."""
    found = re.search(r'exec\(open\("(.+?)"\)\.read\(\)\)', Path(__file__).read_text(encoding='utf-8'))
    return Path(found.group(1)).resolve().parent.parent if found else Path(__file__).resolve().parent.parent


sys.path.insert(0, str(package_root()))

project = 'walker_dynamics'
author = 'walker_dynamics developers'
copyright = 'the walker_dynamics developers. License: Apache-2.0'
master_doc = 'index'
source_suffix = {'.rst': 'restructuredtext', '.md': 'markdown'}

# rosdoc2's own copies of this folder (user_docs), its standard-documents pages and its README include
# would be second copies of pages that index.rst already holds: not documents of their own.
exclude_patterns = ['user_docs', 'user_docs/**', 'user_docs.rst', 'standard_docs', 'standard_docs/**',
                    'standards.rst', '__readme_include.rst', 'docs_build', 'docs_output']

myst_heading_anchors = 3

autodoc_default_options = {'members': True, 'show-inheritance': True, 'ignore-module-all': True}

rosdoc2_settings = {
    'enable_breathe': False,
    'enable_exhale': False,
}


def builtins_are_builtins(app, doctree) -> None:
    """A builtin in an annotation (``msg_type: type``) is the builtin, not a documented attribute of that
    name (``SignalSpec.type``): Python's fuzzy search would find those first."""
    for node in doctree.findall(pending_xref):
        if node.get('refdomain') == 'py' and node.get('reftype') == 'class' and hasattr(builtins, node['reftarget']):
            node['reftarget'] = 'builtins.' + node['reftarget']


def setup(app):
    app.connect('doctree-read', builtins_are_builtins)
