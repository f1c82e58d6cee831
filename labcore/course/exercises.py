"""Let a lesson go on when a student's answer is not written yet (or is wrong).

A graded question asks the student to write one small function; later cells of
the lesson use it. In the student version the function is a stub (its body is
``...``, so it returns ``None``). :func:`use_answer` tries the student's
function on one probe input and compares it with the library's reference:

- it runs and agrees: the lesson goes on with the student's function;
- it raises ``NotImplementedError``, returns ``None`` or disagrees: the lesson
  goes on with the reference and says so, visibly, so that the rest of the
  notebook still runs and still shows the right pictures.

The probe is not a grader: grading happens in the questions' tests
(``grader.check("q1")`` for the public ones, the autograder for the hidden ones).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np


def _same(answer: Any, expected: Any, atol: float, rtol: float) -> bool:
    if isinstance(expected, (tuple, list)):
        return isinstance(answer, (tuple, list)) and len(answer) == len(expected) and all(
            _same(a, e, atol, rtol) for a, e in zip(answer, expected))
    if isinstance(expected, dict):
        return isinstance(answer, dict) and answer.keys() == expected.keys() and all(
            _same(answer[k], expected[k], atol, rtol) for k in expected)
    try:
        import torch
        if isinstance(answer, torch.Tensor):
            answer = answer.detach().cpu().numpy()
        if isinstance(expected, torch.Tensor):
            expected = expected.detach().cpu().numpy()
    except ImportError:  # torch is pinned in the lab; the helper works without it
        pass
    try:
        a, e = np.asarray(answer, dtype=float), np.asarray(expected, dtype=float)
    except (TypeError, ValueError):
        return False
    return a.shape == e.shape and bool(np.allclose(a, e, atol=atol, rtol=rtol, equal_nan=False))


def use_answer(student: Callable, reference: Callable, *probe_args, name: str | None = None, atol: float = 1e-8,
               rtol: float = 1e-6, **probe_kwargs) -> Callable:
    """The function the rest of the lesson should call: the student's if it works on the probe, else ``reference``.

    ``probe_args`` / ``probe_kwargs`` are one input both functions are called on;
    answers are compared with ``numpy.allclose(atol, rtol)`` (tensors, tuples
    and dicts of arrays are compared element by element).
    """
    label = name or getattr(student, "__name__", "your function")
    expected = reference(*probe_args, **probe_kwargs)
    try:
        answer = student(*probe_args, **probe_kwargs)
    except NotImplementedError:
        answer, problem = None, "is not implemented yet"
    except Exception as error:  # a student's bug must not stop the lesson; say what it was
        answer, problem = None, f"raised {type(error).__name__}: {error}"
    else:
        problem = None if answer is not None else "returned None (not written yet?)"
    if problem is None and not _same(answer, expected, atol, rtol):
        problem = "gives a different answer from the library's on a test input"
    if problem is None:
        print(f"using your {label}")
        return student
    module = getattr(reference, "__module__", "labcore")
    print(f"NOTE: your {label} {problem}; the rest of this notebook uses "
          f"{module}.{getattr(reference, '__name__', label)} instead. Check your answer with grader.check(...).")
    return reference
