import pytest

from labcore.core.profiles import by_profile, current_profile


def test_default_is_lab(monkeypatch):
    monkeypatch.delenv("LAB_PROFILE", raising=False)
    assert current_profile() == "lab"


@pytest.mark.parametrize("name", ["smoke", "lab", "paper", " Smoke "])
def test_known_profiles(monkeypatch, name):
    monkeypatch.setenv("LAB_PROFILE", name)
    assert current_profile() == name.strip().lower()


def test_unknown_profile_names_the_choices(monkeypatch):
    monkeypatch.setenv("LAB_PROFILE", "fast")
    with pytest.raises(ValueError, match="smoke, lab, paper"):
        current_profile()


def test_by_profile_picks_and_falls_back():
    assert by_profile(1, 2, 3, profile="smoke") == 1
    assert by_profile(1, 2, 3, profile="lab") == 2
    assert by_profile(1, 2, 3, profile="paper") == 3
    assert by_profile(1, 2, profile="paper") == 2
    with pytest.raises(ValueError):
        by_profile(1, 2, profile="huge")
