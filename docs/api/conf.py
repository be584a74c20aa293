"""Sphinx configuration of the API reference (``sphinx-build -W -b html docs/api docs/api/_build``)."""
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
nitpicky = False
# Names outside this project (no network in CI, so no intersphinx): not checked.
nitpick_ignore_regex = [(r"py:.*", r"(torch|np|numpy|scipy|cvxpy|cp|osqp|daqp|numba|nn|optuna|dask|collections)\..*"),
                        (r"py:.*", r"(Tensor|ndarray|Module|Callable|Sequence|Iterable|Any|Path)")]
