"""Sphinx configuration of torchvm's documentation site.

    pip install -e ".[docs]" && sphinx-build -W -b html docs docs/_build/html

Markdown pages (MyST), the furo theme, the API reference generated from the docstrings
(autosummary + autodoc, Google-style sections through napoleon), equations typeset by a MathJax
copy that ships in the ``sphinx-mathjax-offline`` wheel (so the built site renders them without a
network). Nothing is executed here but the imports autodoc needs: the tutorials' code runs in the
test suite (``tests/test_docs.py``).

Why Sphinx rather than mkdocs-material with mkdocstrings: autodoc imports the package and reads
its Google-style docstrings (napoleon) as they are; autosummary derives each module's reference
from its ``__all__``, so the reference covers the public API by construction and a new submodule
is one line of ``api/index.md``; ``-W`` turns every docutils and cross-reference problem into an
error; MyST keeps the pages Markdown that GitHub renders too, with Sphinx's toctrees (a glob over
``results/``) and ``include`` (the committed result tables, verbatim). furo is a plain,
fast theme with a light/dark mode and no JavaScript framework.

``_static/getting_started.png`` is the built getting-started page as headless Chromium renders it
(Debian's ``chromium --headless --no-sandbox --disable-gpu --disable-background-networking
--disable-component-update --disable-sync --no-first-run --user-data-dir=<a fresh folder>
--hide-scrollbars --window-size=1280,2200 --screenshot=…``, the site served on 127.0.0.1): the
equations typeset offline, the tables rendered.

The build also fails (a warning under ``-W``) on a broken internal link or anchor of the built
pages (:func:`check_html_links`, the local link check) and on a name of a documented module's
``__all__`` without an entry (:func:`check_api_coverage`).
"""

from __future__ import annotations

import importlib
import inspect
import re
import sys
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote

from sphinx.pycode import ModuleAnalyzer

import torchvm

project = "torchvm"
author = "the torchvm authors"
copyright = "the torchvm authors"
release = version = torchvm.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx-mathjax-offline",  # a local MathJax 3 in _static/mathjax: no CDN
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
root_doc = "index"
exclude_patterns = ["_build", "_templates", "**/.ipynb_checkpoints"]
templates_path = ["_templates"]

myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence", "deflist"]
myst_heading_anchors = 4  # [text](page.md#a-heading) links resolve (and are checked)
suppress_warnings = ["myst.header"]  # results pages keep the tables' own heading levels

html_theme = "furo"
html_title = f"torchvm {release}"
html_static_path = ["_static"]
html_show_sourcelink = False
html_copy_source = False

# The API reference: one page per public object of the modules listed in api/index.md. A module's
# members are its __all__ (the re-exported public API), imported or not.
autosummary_generate = True
autosummary_generate_overwrite = True
autosummary_imported_members = True
autosummary_ignore_module_all = False
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_class_signature = "separated"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False

linkcheck_ignore = [r"https?://.*"]  # `-b linkcheck` checks the local targets only (no network in CI)
linkcheck_anchors = False


API_INDEX = Path(__file__).parent / "api" / "index.md"


def documented_modules() -> list[str]:
    """The modules of the API reference: the autosummary list of api/index.md."""
    text = API_INDEX.read_text()
    block = text.split(".. autosummary::", 1)[1].split("```", 1)[0]
    return [line.strip() for line in block.splitlines() if line.strip() and not line.strip().startswith(":")]


def check_api_coverage(app, env) -> None:
    """Warn (an error under -W) for every name of a documented module's ``__all__`` that has no
    entry in the reference, and for a public submodule missing from the list."""
    from sphinx.util import logging

    log = logging.getLogger("torchvm.api")
    modules = documented_modules()
    objects = env.get_domain("py").objects
    for required in ("torchvm", *REQUIRED_SUBMODULES):
        if in_package(required) and required not in modules:
            log.warning(f"api/index.md: the public module {required} is not in the API reference")
    for name in modules:
        module = importlib.import_module(name)
        for member in getattr(module, "__all__", ()):
            home = "torchvm" if member in reexported().get(name, ()) else name
            if f"{home}.{member}" not in objects:
                log.warning(f"api/index.md: {name}.{member} (in {name}.__all__) has no entry in the API reference")


#: Public submodules the reference must list whenever they exist (torchvm.identify once it lands).
REQUIRED_SUBMODULES = ("torchvm.deploy", "torchvm.export", "torchvm.minimax", "torchvm.identify")


def in_package(module: str) -> bool:
    """Whether ``module`` (``torchvm.x.y``) is a file of the torchvm package this build documents."""
    base = Path(torchvm.__file__).parent.joinpath(*module.split(".")[1:])
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def reexported() -> dict[str, list[str]]:
    """``{module: names of its __all__ that torchvm re-exports as the same object}``: those get
    their index entry on the torchvm page only (one target per object for cross-references)."""
    out = {}
    for name in documented_modules():
        if name != "torchvm":
            module = importlib.import_module(name)
            out[name] = [m for m in getattr(module, "__all__", ())
                         if m in torchvm.__all__ and getattr(torchvm, m) is getattr(module, m)]
    return out


autosummary_context = {"reexported": reexported()}


def data_docstring(app, what, name, obj, options, lines) -> None:
    """A constant's own ``#:`` comment, not its type's docstring: autodoc falls back to the type's
    (``tuple``, ``dict``) for a constant without a comment in the module it is documented in (a
    re-exported one has its comment where it is defined)."""
    if what != "data" or not lines or not type(obj).__doc__:
        return
    if lines[0].strip() != inspect.cleandoc(type(obj).__doc__).splitlines()[0].strip():
        return
    short = name.rpartition(".")[2]
    lines[:] = []
    for modname, module in sorted(sys.modules.items()):
        if modname.startswith("torchvm.") and getattr(module, short, None) is obj:
            comment = ModuleAnalyzer.for_module(modname).find_attr_docs().get(("", short))
            if comment:
                lines[:] = list(comment)
                return


class _Links(HTMLParser):
    """The ids and the relative link targets (href, src) of one HTML page."""

    def __init__(self):
        super().__init__()
        self.ids, self.targets = set(), []

    def handle_starttag(self, tag, attrs):
        for key, value in attrs:
            if key == "id" and value:
                self.ids.add(value)
            elif key in ("href", "src") and value and not re.match(r"^([a-z][a-z0-9+.-]*:|//|#$)", value):
                self.targets.append(value)


def check_html_links(app, exc) -> None:
    """Warn (an error under -W) for every internal link of the built site whose file or anchor does
    not exist: the local half of a link check (the external half needs a network)."""
    if exc is not None or app.builder.format != "html":
        return
    from sphinx.util import logging

    log = logging.getLogger("torchvm.links")
    out = Path(app.outdir)
    pages = {}
    for page in out.rglob("*.html"):
        parser = _Links()
        parser.feed(page.read_text(encoding="utf-8"))
        pages[page.resolve()] = parser
    for page, parser in sorted(pages.items()):
        for target in parser.targets:
            path, _, anchor = unquote(target).partition("#")
            path = path.partition("?")[0]
            file = (page.parent / path).resolve() if path else page
            if not file.exists():
                log.warning(f"{page.relative_to(out.resolve())}: broken link to {target}")
            elif anchor and file in pages and anchor not in pages[file].ids:
                log.warning(f"{page.relative_to(out.resolve())}: link to a missing anchor {target}")


def setup(app):
    app.connect("env-check-consistency", check_api_coverage)
    app.connect("build-finished", check_html_links)
    app.connect("autodoc-process-docstring", data_docstring)
