"""TokenStore: car ids are checked whole, tokens persist and authenticate only their own car."""

from __future__ import annotations

from pathlib import Path

import pytest

from server import auth
from server.auth import AuthError, TokenStore


def test_car_tokens_persist_and_map_back_to_their_car(tmp_path: Path) -> None:
    store = TokenStore(tmp_path)
    a, b = store.car_token("car-a"), store.car_token("car-b")
    assert a != b and store.car_token("car-a") == a
    again = TokenStore(tmp_path)  # read back from tokens.json
    assert again.car_for_token(a) == "car-a" and again.car_for_token(b) == "car-b"
    assert again.operator_token == store.operator_token and not again.generated
    for wrong in (None, "", store.operator_token, a + "x"):
        with pytest.raises(AuthError):
            again.car_for_token(wrong)


@pytest.mark.parametrize("car_id", ["", "car\n", "car a", "../car", "-car", "c" * 65, "car/1"])
def test_invalid_car_ids_get_no_token(tmp_path: Path, car_id: str) -> None:
    store = TokenStore(tmp_path)
    with pytest.raises(ValueError, match="invalid car id"):
        store.car_token(car_id)
    assert store.car_ids() == []


def test_new_tokens_never_start_with_a_dash(monkeypatch: pytest.MonkeyPatch) -> None:
    # `drivelab car --token -abc...` would read the token as a flag: such draws are drawn again.
    draws = iter(["-starts-with-a-dash", "--two", "fine-token"])
    monkeypatch.setattr(auth.secrets, "token_urlsafe", lambda n: next(draws))
    assert auth.new_token() == "fine-token"
