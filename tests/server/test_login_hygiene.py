"""Log-in and upload refusals reveal nothing: an unknown username costs the same password-hash
work as a wrong password; an invalid date of birth is refused without echoing it."""

from __future__ import annotations

from argon2 import PasswordHasher
from kinegait.server import service as service_mod
from kinegait.server.demo import synthetic_report


def test_unknown_username_costs_a_password_verification(world, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    calls: list[str] = []
    real = service_mod.verify_password

    def counting(hasher: PasswordHasher, stored: str, password: str) -> bool:
        calls.append(stored)
        return real(hasher, stored, password)

    monkeypatch.setattr(service_mod, "verify_password", counting)
    for username in ("docA", "nobody-here"):
        r = world.client.post("/api/v1/auth/token", json={"username": username, "password": "wrong password"})
        assert r.status_code == 401 and r.json()["detail"] == "wrong username or password"
    assert len(calls) == 2  # one argon2 verification each (the unknown one against a dummy hash)
    assert calls[1].startswith("$argon2id$") and calls[1] != calls[0]
    # The dummy hash never lets anyone in, even a password it would verify.
    monkeypatch.setattr(service_mod, "verify_password", lambda hasher, stored, password: True)
    r = world.client.post("/api/v1/auth/token", json={"username": "nobody-here", "password": "anything"})
    assert r.status_code == 401, r.text
    monkeypatch.setattr(service_mod, "verify_password", real)
    assert world.client.post("/api/v1/auth/token", json={"username": "docA", "password": "correct horse battery"}
                             ).status_code == 200


def test_invalid_date_of_birth_is_not_echoed(world) -> None:  # type: ignore[no-untyped-def]
    dob = "12/03/1950"
    r = world.upload("dispA", "A031", synthetic_report("A031-v1", "A031", seed=31),
                     personal={"name": "Zed Zephyr", "date_of_birth": dob})
    assert r.status_code == 400 and "date_of_birth" in r.json()["detail"] and "YYYY-MM-DD" in r.json()["detail"]
    assert dob not in r.text


def test_failed_log_ins_under_new_names_do_not_grow_without_end(world, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    svc = world.svc
    monkeypatch.setattr(service_mod, "_FAILURES_PRUNE_AT", 50)
    clock = [1000.0]
    monkeypatch.setattr(service_mod.time, "monotonic", lambda: clock[0])
    for i in range(200):  # one failure each under a new name, 10 s apart (the window is 300 s)
        clock[0] += 10.0
        svc._throttled(f"user{i}", failed=True)
    assert len(svc._failures) <= 51 and "user0" not in svc._failures and "user199" in svc._failures
    # A locked username stays locked across the pruning.
    for _ in range(svc.settings.login_max_failures):
        svc._throttled("docA", failed=True)
    for i in range(100):
        svc._throttled(f"other{i}", failed=True)
    assert svc._throttled("docA")
