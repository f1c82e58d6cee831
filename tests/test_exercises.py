"""labcore.course.exercises.use_answer: the lesson goes on with the student's function only when it works."""

import numpy as np

from labcore.course.exercises import use_answer


def reference(x):
    return 2 * np.asarray(x)


def test_a_correct_answer_is_used(capsys):
    def mine(x):
        return np.asarray(x) + np.asarray(x)
    assert use_answer(mine, reference, [1.0, 2.0]) is mine
    assert "using your mine" in capsys.readouterr().out


def test_a_stub_an_error_and_a_wrong_answer_fall_back_to_the_reference(capsys):
    def stub(x):
        ...

    def raises(x):
        raise NotImplementedError

    def crashes(x):
        return x.no_such_attribute

    def wrong(x):
        return 3 * np.asarray(x)

    def wrong_shape(x):
        return np.zeros(5)

    for student, says in ((stub, "returned None"), (raises, "not implemented"), (crashes, "raised AttributeError"),
                          (wrong, "different answer"), (wrong_shape, "different answer")):
        assert use_answer(student, reference, [1.0, 2.0]) is reference
        out = capsys.readouterr().out
        assert says in out and "reference" in out and "grader.check" in out


def test_tuples_and_nan_are_compared_element_by_element():
    def ref(x):
        return np.ones(2), np.zeros(3)

    assert use_answer(lambda x: (np.ones(2), np.zeros(3)), ref, 0) is not ref
    assert use_answer(lambda x: (np.ones(2),), ref, 0) is ref
    assert use_answer(lambda x: (np.ones(2), np.full(3, np.nan)), ref, 0) is ref
