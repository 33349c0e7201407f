"""vanir-torch: TEXPLORE-VANIR (Hester & Stone 2012) in PyTorch.

Importing it registers the project's gymnasium envs (`vanir/LightWorld-v0`), as importing `envs`
does; `gymnasium.register_envs(vanir_torch)` says so to linters."""

import envs as _envs

__version__ = "0.1.0"

# The envs package is a top-level name: a folder or module called envs in the working directory
# comes first on sys.path and hides ours, which would fail later with a puzzling error.
if not hasattr(_envs, "LIGHT_WORLD_ID"):
    _where = getattr(_envs, "__file__", None) or next(iter(_envs.__path__), "envs")
    raise ImportError(f"{_where} is not vanir-torch's envs package "
                      "but shadows it: rename that envs folder or module, or run from another folder")
