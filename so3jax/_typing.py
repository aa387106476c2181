"""Shape-annotated array types for the public signatures (jaxtyping).

``Float[Array, "*batch 3 3"]`` reads "an array of floats whose last two axes are 3 x 3";
``*batch`` names the leading axes, and ``*#batch`` marks arguments whose leading axes
broadcast against each other. Static checkers (pyright) see plain ``Array`` /
``ArrayLike``. The shapes are checked at run time only by the test suite, which
imports so3jax under jaxtyping's import hook: a normal import adds no checks, so a
wrong trailing shape raises so3jax's own ``ValueError`` (naming the function, the
expected and the received shape), as the API contract says.

jaxtyping is optional at run time: without it the names below are stand-ins whose
subscripts give back the array type.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from jaxtyping import Bool, Float, Real
else:
    try:
        from jaxtyping import Bool, Float, Real
    except ImportError:  # annotations stay readable; nothing checks them

        class _Shaped:
            def __class_getitem__(cls, item):
                return item[0]

        Bool = Float = Real = _Shaped

__all__ = ["Bool", "Float", "Real"]
