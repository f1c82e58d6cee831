"""labcore.course.setup_check: pins read from environment.txt, mismatches reported, missing packages named with the fix."""

from importlib import metadata

import pytest

from labcore.course import setup_check


def test_pins_are_read_with_extras_and_comments(tmp_path):
    env = tmp_path / "environment.txt"
    env.write_text("# comment\ntorch==2.13.0\nrerun-sdk[notebook]==0.41.0  # viewer\n\nnumpy>=2\n")
    assert setup_check.pinned_versions(env) == {"torch": "2.13.0", "rerun-sdk": "0.41.0"}


def test_every_pin_of_the_repository_is_installed():
    report = setup_check.check_environment()
    assert set(setup_check.pinned_versions()) >= {"torch", "numpy", "otter-grader"}
    assert report.mismatched == {}, report.mismatched


def test_a_missing_package_names_the_fix(tmp_path, monkeypatch):
    env = tmp_path / "environment.txt"
    env.write_text("numpy==1.0.0\nno-such-package-anywhere==1.0\n")
    monkeypatch.setattr(setup_check, "ENVIRONMENT_FILE", env)
    with pytest.raises(ImportError, match="no-such-package-anywhere.*make install"):
        setup_check.check_environment()
    env.write_text("numpy==1.0.0\n")
    report = setup_check.check_environment(lesson="01")
    assert report.mismatched == {"numpy": ("1.0.0", metadata.version("numpy"))}


def test_headless_render_works():
    assert setup_check.check_environment(render=True).render_ok


def test_a_lessons_expected_time_is_its_committed_runs(monkeypatch):
    minutes = setup_check.recorded_minutes("01")
    assert f"about {max(1, round(minutes))} min" in setup_check.expected_time("01", "lab")
    assert setup_check.SMOKE_MINUTES in setup_check.expected_time("01", "smoke")
    assert "not recorded" in setup_check.expected_time("01", "paper")
    assert "unknown" in setup_check.expected_time("99", "lab")
