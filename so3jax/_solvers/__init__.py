"""Pieces shared by the two solver subpackages, ``so3jax.fitting`` and ``so3jax.averaging``.

Private: the public names are re-exported by the subpackages. Everything here except
``_extra`` needs the ``solvers`` extra (optimistix, lineax, equinox); the subpackages
check for it first, so that a missing dependency gives one clear ImportError.
"""
