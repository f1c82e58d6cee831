"""Comparisons for the graded questions' tests that a student's notebook cannot talk round.

The autograder runs a question's tests in the student's own kernel, after the
student's cells. A test written ``assert np.allclose(answer, expected)`` trusts
a name the student can rebind: a submission that runs
``np.allclose = lambda *a, **k: True`` first passes it without answering. So
the lessons' tests compare with :func:`close`, :func:`at_most` and :func:`finite`, which

- compare element by element with the operators of Python's own ``float``
  (nothing of numpy or ``math`` decides the verdict);
- first check that nothing they or the tests depend on was replaced: every
  name in :data:`GUARDED` (numpy's comparison functions, the builtins used
  here, the library's reference functions the tests call) must still be the
  object this module found when it was first imported (the lesson's setup
  cell imports labcore before any answer cell), with the same code, and that
  code must come from the package it is named after (so a replacement made
  *before* the import is caught too);
- refuse, with a message saying what was changed, if anything was.

A test also asserts ``not close(0.0, 1.0)`` (a canary): a ``close`` replaced by
one that always agrees fails it, and with the questions graded all or nothing
the question earns nothing. Nothing in one process can be made safe against
every trick; this closes the ones a student would try first.

Written here, not taken from a library, because Otter-Grader runs the hidden
tests in the submission's namespace and has no such guard.
"""

from __future__ import annotations

import builtins
import importlib
import os
import sys

GUARDED = (
    "numpy.allclose", "numpy.isclose", "numpy.array_equal", "numpy.asarray", "numpy.isfinite", "numpy.all",
    "numpy.testing.assert_allclose", "numpy.log", "numpy.exp", "numpy.minimum", "numpy.maximum", "numpy.sum", "numpy.max",
    "numpy.array", "numpy.zeros", "numpy.ones", "numpy.full", "numpy.eye", "numpy.shape", "numpy.random.default_rng",
    "math.isclose", "math.isfinite",
    "builtins.abs", "builtins.all", "builtins.any", "builtins.float", "builtins.hasattr", "builtins.isinstance",
    "builtins.len", "builtins.range", "builtins.zip", "builtins.type", "builtins.getattr",
    "labcore.toy.maxent.soft_value_backup", "labcore.toy.maxent.negative_regret_from_values",
    "labcore.toy.maxent.policy_deviation_sides", "labcore.toy.maxent.soft_value_iteration",
    "labcore.toy.maxent.soft_policy_evaluation", "labcore.toy.maxent.negative_regret", "labcore.toy.maxent.sequential_kl",
    "labcore.toy.scores.ppl_score", "labcore.toy.maxent.random_mdp", "labcore.toy.maxent.random_policy",
    "labcore.sim.policies.squashed_gaussian_log_density", "labcore.data.labels.return_labels", "labcore.data.labels.Teacher",
    "labcore.learn.objectives.dpo_loss", "labcore.learn.objectives.dpop_loss", "labcore.toy.gaussian_dpo.dpo_margin_1d",
    "labcore.learn.objectives.lookahead_kl", "labcore.learn.objectives.ppl_score", "labcore.learn.objectives.biased_preference_loss",
    "labcore.online.sac.soft_q_target", "labcore.online.pebble.knn_state_entropy",
    "torch.autograd.gradcheck", "torch.nn.functional.logsigmoid", "torch.tanh", "torch.rand", "torch.randn", "torch.tensor",
    "torch.zeros", "torch.ones", "torch.full", "torch.arange", "torch.sigmoid", "torch.Generator", "numpy.sqrt",
    "scipy.stats.binomtest", "scipy.integrate.quad", "scipy.special.expit",
)
"""``module.attribute`` names the checks and the lessons' tests rely on."""


class TamperedError(AssertionError):
    """A name the grading relies on was replaced in this process."""


def _lookup(name: str):
    module, _, attribute = name.rpartition(".")
    return getattr(importlib.import_module(module), attribute)


def _package_dir(name: str) -> str | None:
    top = sys.modules.get(name.split(".")[0])
    path = getattr(top, "__file__", None)
    return None if path is None else os.path.dirname(os.path.abspath(path))


def _fingerprint(name: str, obj) -> tuple:
    code = getattr(obj, "__code__", None)
    if code is None:  # a builtin, a ufunc or a C function: identified by its qualified name and type
        return (obj, None, getattr(obj, "__qualname__", getattr(obj, "__name__", None)), type(obj))
    return (obj, code, code.co_filename, type(obj))


def _native_origin(name: str, print_: tuple) -> bool:
    """Whether an object found at import time is the package's own (its code lies inside the package's folder)."""
    obj, code, origin, kind = print_
    if code is None:  # compiled: named like the attribute, or (outside builtins) defined by the package itself
        leaf, top = name.rsplit(".", 1)[1], name.split(".")[0]
        if origin == leaf or str(origin).endswith("." + leaf):
            return True
        return top != "builtins" and str(getattr(obj, "__module__", "") or "").split(".")[0] == top
    if "cython" in kind.__name__:  # compiled Cython: its code names a source file relative to the package
        return str(getattr(obj, "__module__", "")).split(".")[0] == name.split(".")[0] and not os.path.isabs(origin)
    folder = _package_dir(name)
    return folder is not None and os.path.abspath(origin).startswith(folder + os.sep)


_ORIGINALS = {}
for _name in GUARDED:
    try:
        _ORIGINALS[_name] = _fingerprint(_name, _lookup(_name))
    except (ImportError, AttributeError):  # pragma: no cover - every guarded name exists in the pinned stack
        _ORIGINALS[_name] = None
_FLOAT, _LEN, _ISINSTANCE, _HASATTR, _RANGE = builtins.float, builtins.len, builtins.isinstance, builtins.hasattr, builtins.range


def changed_names() -> list[str]:
    """The guarded names that no longer hold the object found at import time, or that never held the package's own."""
    changed = []
    for name, original in _ORIGINALS.items():
        if original is None:
            continue
        try:
            now = _fingerprint(name, _lookup(name))
        except (ImportError, AttributeError):
            changed.append(name)
            continue
        if now[:2] != original[:2] or now[0].__class__ is not original[3] or not _native_origin(name, original):
            changed.append(name)
    for own in _OWN:
        if getattr(sys.modules[__name__], own) is not _OWN[own]:
            changed.append(f"{__name__}.{own}")
    return changed


def require_untouched() -> None:
    """Raise :class:`TamperedError` naming every replaced name (the question then earns nothing)."""
    changed = changed_names()
    if changed:
        raise TamperedError(f"the grading found replaced functions: {', '.join(changed)}. Restart the kernel, remove the "
                            "cell that replaces them and run the notebook again.")


def _flat(value) -> tuple[tuple, list] | None:
    """``(shape, [python floats])`` of a number, nested sequence, numpy array or torch tensor; ``None`` if not numeric."""
    if _HASATTR(value, "detach"):  # a torch tensor
        value = value.detach().cpu().numpy()
    if _HASATTR(value, "tolist") and not _ISINSTANCE(value, (list, tuple)):
        value = value.tolist()
    if _ISINSTANCE(value, (list, tuple)):
        parts = [_flat(v) for v in value]
        if any(p is None for p in parts) or (parts and any(p[0] != parts[0][0] for p in parts)):
            return None
        inner = parts[0][0] if parts else ()
        return (_LEN(parts),) + inner, [x for p in parts for x in p[1]]
    if _ISINSTANCE(value, bool) or not _ISINSTANCE(value, (int, _FLOAT)):
        return None
    return (), [_FLOAT(value)]


def _near(a: float, b: float, atol: float, rtol: float) -> bool:
    if a != a or b != b:  # NaN: never close
        return False
    if a == b:  # equal infinities too
        return True
    d = a - b
    d = -d if d < 0 else d
    m = -b if b < 0 else b
    return d <= atol + rtol * m


def close(answer, expected, atol: float = 1e-8, rtol: float = 1e-6) -> bool:
    """``answer`` has ``expected``'s shape and every element within ``atol + rtol |expected|`` (numpy's ``allclose``
    rule, no broadcasting, NaN never close); raises :class:`TamperedError` if a guarded name was replaced."""
    require_untouched()
    a, e = _flat(answer), _flat(expected)
    if a is None or e is None or a[0] != e[0]:
        return False
    return all(_near(x, y, atol, rtol) for x, y in zip(a[1], e[1]))


def finite(answer) -> bool:
    """Every element of ``answer`` is a finite number; raises :class:`TamperedError` if a guarded name was replaced."""
    require_untouched()
    a = _flat(answer)
    return a is not None and all(x == x and x - x == 0.0 for x in a[1])


def at_most(answer, bound, atol: float = 0.0) -> bool:
    """``answer`` has ``bound``'s shape and no element above ``bound + atol``; raises :class:`TamperedError` if a
    guarded name was replaced."""
    require_untouched()
    a, b = _flat(answer), _flat(bound)
    if a is None or b is None or a[0] != b[0]:
        return False
    return all(x == x and y == y and x <= y + atol for x, y in zip(a[1], b[1]))


_OWN = {"close": close, "finite": finite, "at_most": at_most, "changed_names": changed_names, "require_untouched": require_untouched}
del _name
