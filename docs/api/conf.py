"""Sphinx configuration of the API reference (``sphinx-build -W -b html docs/api docs/api/_build``).

Every cross-reference is checked (``nitpicky``): a name that resolves to nothing documented
fails the build. Docstrings name objects as users import them (``esn_torch.ESN``,
``ESN.fit_cv`` inside ``esn_torch``); :func:`_canonical` follows such a name to where the
object is defined and documented (``esn_torch.esn.ESN``).
"""
import importlib
import inspect
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

project = "esn-mpc"
extensions = ["sphinx.ext.autodoc", "sphinx.ext.napoleon"]
autodoc_member_order = "bysource"
autodoc_typehints = "none"
autodoc_inherit_docstrings = False
autodoc_default_options = {"members": True, "show-inheritance": True}
napoleon_google_docstring = True
napoleon_numpy_docstring = False
html_theme = "alabaster"
exclude_patterns = ["_build"]
nitpicky = True
# Names outside this project (no network in CI, so no intersphinx): not checked.
nitpick_ignore_regex = [
    (r"py:.*", r"(torch|np|numpy|scipy|cvxpy|cp|osqp|daqp|numba|nn|optuna|dask|collections|abc|argparse|"
               r"concurrent|matplotlib|enum|typing|dataclasses|threading|reservoirpy)(\..*)?"),
    (r"py:.*", r"(Tensor|ndarray|Module|Callable|Sequence|Iterable|Any|Path|Enum|str|int|float|bool|dict|list|"
               r"tuple|object|None)"),
]


def _lookup(name: str):
    """``(module name, object)`` of the dotted ``name`` (a module, then attributes), or ``None``."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        owner = obj.__name__
        try:
            for p in parts[i:]:
                owner = obj.__name__ if inspect.ismodule(obj) else owner
                obj = getattr(obj, p)
        except AttributeError:
            return None
        return owner, obj
    return None


def _canonical(target: str, module: str | None):
    """Where ``target`` (as written in a docstring of ``module``) is defined: candidate full names."""
    seen = []
    scopes = [""] if module is None else ["", module + ".", module.split(".")[0] + "."]
    for scope in scopes:
        found = _lookup(scope + target)
        if found is None:
            continue
        owner, obj = found
        mod, qual = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
        if inspect.ismodule(obj):
            seen.append(obj.__name__)
        elif isinstance(mod, str) and isinstance(qual, str) and "<" not in qual:
            seen.append(f"{mod}.{qual}")
        else:                                                   # data: a module's or a class's attribute
            seen.append(f"{owner}.{target.rsplit('.', 1)[-1]}")
            if "." in target:
                parent = _lookup(scope + target.rsplit(".", 1)[0])
                if parent is not None and inspect.isclass(parent[1]):
                    seen.append(f"{parent[1].__module__}.{parent[1].__qualname__}.{target.rsplit('.', 1)[-1]}")
    return seen


def _resolve(app, env, node, contnode):
    """A reference Sphinx did not find: the object's defining name, then its name within the
    class the docstring documents, then the one documented object whose name ends with it."""
    if node.get("refdomain") != "py":
        return None
    domain = env.get_domain("py")
    target = node["reftarget"].lstrip("~.")
    names = _canonical(target, node.get("py:module"))
    if node.get("py:class") and node.get("py:module"):
        names += _canonical(f"{node['py:class']}.{target}", node.get("py:module"))
    for name in names:
        for typ in (node["reftype"], "obj"):
            found = domain.resolve_xref(env, node["refdoc"], app.builder, typ, name, node, contnode)
            if found is not None:
                return found
    node["refspecific"] = True
    return domain.resolve_xref(env, node["refdoc"], app.builder, "obj", target, node, contnode)


def _napoleon_except_attributes(app):
    """Napoleon reads an attribute's first line ``X: y`` as "type: description"; here an
    attribute's docstring is prose, so napoleon formats only the other docstrings."""
    from sphinx.ext import napoleon

    def process(app, what, name, obj, options, lines):
        if what not in ("attribute", "data", "property"):
            napoleon._process_docstring(app, what, name, obj, options, lines)

    for listener in list(app.events.listeners["autodoc-process-docstring"]):
        if listener.handler is napoleon._process_docstring:
            app.disconnect(listener.id)
    app.connect("autodoc-process-docstring", process)


def setup(app):
    app.connect("missing-reference", _resolve)
    _napoleon_except_attributes(app)
