"""Run-time checks of the shape annotations (jaxtyping + beartype).

A plain ``import so3jax`` leaves the annotations unchecked, so a wrong trailing shape
raises so3jax's own ``ValueError`` naming the function, the expected and the received
shape (the API contract, checked in test_transforms.py). Here a fresh interpreter
imports so3jax under jaxtyping's import hook with beartype as the checker (what
``pytest --jaxtyping-packages=so3jax,beartype.beartype`` does) and, for every public
function whose arrays are annotated, builds inputs from the annotation itself:

- valid inputs must pass the checks (arguments and result): batch shapes () and
  (3, 1, 2, 1), broadcasting leading axes (batches (3, 1, 2, 1) and (2, 4)),
  float64 / float32 / int, and under ``jax.jit`` (half precision is covered by
  test_transforms.py); one eager call per function, the other cases traced
  (``jax.eval_shape``, ``jit(...).lower``): the checks run on the traced shapes and
  dtypes alike, and nothing else compiles;
- an input with a wrong trailing shape must be stopped by the annotation
  (``TypeCheckError``), which shows that the checks are live and that the annotated
  trailing shapes are the ones ``prepare`` enforces.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

import so3jax

SCRIPT = textwrap.dedent(
    r'''
    import inspect, json, re, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_numpy_rank_promotion", "raise")
    import jax.numpy as jnp
    import numpy as np
    from jaxtyping import TypeCheckError, install_import_hook

    with install_import_hook("so3jax", "beartype.beartype"):
        import so3jax

    ANNOTATION = re.compile(r"""^(Real|Float|Bool|Num|Shaped)\[(\w+), ["']([^"']*)["']\]$""")
    # Arguments that are not arrays: the value a valid call uses.
    EXTRA = {"seq": "xyz", "key": jax.random.key(0)}
    rng = np.random.default_rng(0)

    def rotations(shape):
        q = rng.normal(size=(*shape, 4))
        w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
        R = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
             [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
             [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
        return np.moveaxis(np.array(R), (0, 1), (-2, -1))

    def value(core, batch):
        shape = (*batch, *core)
        if core[-2:] == (3, 3):
            return rotations(shape[:-2])
        if core[-1:] == (4,):
            q = rng.normal(size=shape)
            return q / np.linalg.norm(q, axis=-1, keepdims=True)
        if core == ():
            return rng.uniform(0.1, 0.9, size=shape)
        return rng.normal(size=shape)

    def parse(fn):
        """Array parameters as (name, core shape, broadcasts), or None if not annotated."""
        arrays, others = [], {}
        for name, p in inspect.signature(fn).parameters.items():
            m = ANNOTATION.match(str(fn.__annotations__.get(name, "")))
            if m:
                dims = m.group(3).split()
                core = tuple(int(d) if d.isdigit() else 5 for d in dims if "*" not in d)
                arrays.append((name, core, any("#" in d for d in dims)))
            elif p.default is inspect.Parameter.empty:
                if name not in EXTRA:
                    return None
                others[name] = EXTRA[name]
        return (arrays, others) if arrays else None

    def public():
        for prefix, ns in [("so3", so3jax), ("so3.quat", so3jax.quat), ("so3.euler", so3jax.euler)]:
            for name, fn in sorted(vars(ns).items()):
                if not name.startswith("_") and inspect.isfunction(fn):
                    yield f"{prefix}.{name}", fn

    checked, skipped, failures = [], [], []
    for qualname, fn in public():
        spec = parse(fn)
        # to_scipy: host object out; keyframes need increasing 1-D times, not random ones.
        unfit = ("so3.to_scipy", "so3.keyframe_slerp", "so3.rotation_spline")
        if spec is None or qualname in unfit:
            skipped.append(qualname)
            continue
        arrays, others = spec
        broadcasting = len(arrays) > 1 and all(b for _, _, b in arrays)
        # Batched: all (3, 1, 2, 1), or, where the arguments broadcast, mixed batches.
        batched = [(3, 1, 2, 1)] + [(2, 4) if broadcasting else (3, 1, 2, 1)] * (len(arrays) - 1)
        cases = [[()] * len(arrays), batched]
        # One eager call with NumPy inputs; the other cases are traced only
        # (jax.eval_shape: the checks see the same shapes and dtypes, nothing compiles).
        def traced(**kw):
            return jax.eval_shape(lambda a: fn(**a, **others), kw)

        try:
            for batches, call in zip(cases, (fn, traced)):
                args = {n: value(core, b) for (n, core, _), b in zip(arrays, batches)}
                if call is fn:
                    fn(**args, **others)
                else:
                    traced(**args)
            args = {n: value(core, (2,)) for n, core, _ in arrays}
            for dtype in (jnp.float32,):  # the cases above are float64
                traced(**{n: jnp.asarray(a, dtype) for n, a in args.items()})
            ints = {n: np.ones(core, dtype=np.int32) for n, core, _ in arrays}
            traced(**ints)
            jax.jit(lambda a: fn(**a, **others)).lower(args)
        except Exception as e:  # reported to the test
            failures.append(f"{qualname} valid input: {type(e).__name__}: {str(e)[:400]}")
            continue
        checked.append(qualname)
        # One array with a trailing axis too long must be caught by the annotation
        # (a scalar-core argument such as an angle has no wrong trailing shape).
        cored = [(n, core) for n, core, _ in arrays if core]
        if not cored:
            continue
        name, core = cored[0]
        bad = {n: value(c, ()) for n, c, _ in arrays}
        bad[name] = np.zeros((*core[:-1], core[-1] + 1))
        try:
            fn(**bad, **others)
            failures.append(f"{qualname}: wrong shape {bad[name].shape} of {name} accepted")
        except TypeCheckError:
            pass
        except Exception as e:
            failures.append(f"{qualname}: wrong shape gave {type(e).__name__}, not TypeCheckError")
    print("RESULT" + json.dumps({"checked": checked, "skipped": skipped, "failures": failures}))
    '''
)


@pytest.fixture(scope="module")
def report() -> dict:
    pytest.importorskip("jaxtyping")
    pytest.importorskip("beartype")
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=600, check=False
    )
    lines = [line for line in out.stdout.splitlines() if line.startswith("RESULT")]
    assert lines, out.stdout[-3000:] + out.stderr[-3000:]
    return json.loads(lines[-1][len("RESULT") :])


# Public functions whose signatures carry shape annotations (grows as modules gain them).
ANNOTATED = {
    *(
        f"so3.{name}"
        for name in [
            "adjoint", "apply", "apply_jacobian", "between", "compose", "distance", "exp",
            "from_axis_angle", "hat", "inverse", "is_rotation", "left_jacobian",
            "left_jacobian_inverse", "lminus", "log", "lplus", "project", "right_jacobian",
            "right_jacobian_inverse", "rminus", "rplus", "rx", "ry", "rz", "slerp",
            "to_axis_angle", "to_jaxlie", "vee",
            "from_6d", "to_6d", "align_vectors", "align_vectors_rmsd", "umeyama",
            "chordal_mean", "geodesic_mean", "geodesic_median", "reduce",
        ]
    ),
    *(f"so3.euler.{name}" for name in ["to_matrix", "from_matrix", "is_gimbal_locked"]),
    *(
        f"so3.quat.{name}"
        for name in [
            "apply", "canonicalize", "conjugate", "distance", "exp", "from_matrix",
            "from_rotvec", "from_xyzw", "inverse", "log", "multiply", "norm", "normalize",
            "slerp", "to_matrix", "to_rotvec", "to_xyzw",
        ]
    ),
}  # fmt: skip


def test_annotations_hold_on_valid_inputs_and_catch_wrong_shapes(report):
    assert not report["failures"], "\n".join(report["failures"])


def test_every_annotated_function_was_checked(report):
    missing = ANNOTATED - set(report["checked"])
    assert not missing, f"not checked: {sorted(missing)}; skipped: {report['skipped']}"


def test_plain_import_keeps_the_contract_error():
    # Without the hook the annotations are inert: the ValueError of the contract.
    with pytest.raises(ValueError, match=r"so3jax\.exp: expected w of shape \(\.\.\., 3\)"):
        so3jax.exp([1.0, 2.0])


def test_import_without_jaxtyping():
    # jaxtyping is a test dependency only: without it so3jax imports and runs.
    code = (
        "import sys\n"
        "sys.modules['jaxtyping'] = None  # any import of it now fails\n"
        "import so3jax\n"
        "assert so3jax.exp([0.0, 0.0, 1.0]).shape == (3, 3)\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
