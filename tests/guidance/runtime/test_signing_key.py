"""Where the signing key comes from: the flag, a key file only its owner reads, or the environment;
and ``up`` hands it to its parts in their environments, not on their command lines."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from guidance.app.up import LocalStack
from guidance.contracts.scenario import load_scenario
from guidance.runtime.signing_key import ENV_VAR, add_signing_key_arguments, read_key_file, signing_key_hex

KEY = "a5" * 32
OTHER = "3c" * 32


def _parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_signing_key_arguments(p, "test")
    return p.parse_args(list(argv))


def _key_file(tmp_path: Path, text: str, mode: int = 0o600) -> Path:
    f = tmp_path / "mavlink.key"
    f.write_text(text)
    f.chmod(mode)
    return f


def test_flag_then_file_then_environment(tmp_path: Path) -> None:
    f = _key_file(tmp_path, OTHER + "\n")
    env = {ENV_VAR: KEY}
    assert signing_key_hex(_parse("--signing-key", KEY), {}) == KEY
    assert signing_key_hex(_parse("--signing-key-file", str(f)), env) == OTHER
    assert signing_key_hex(_parse(), env) == KEY
    assert signing_key_hex(_parse(), {}) is None
    assert signing_key_hex(_parse(), {ENV_VAR: ""}) is None  # up clears an inherited key this way


def test_flag_and_file_together_are_refused(tmp_path: Path) -> None:
    with pytest.raises(SystemExit):
        _parse("--signing-key", KEY, "--signing-key-file", str(_key_file(tmp_path, KEY)))


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604])
def test_a_key_file_other_users_can_read_is_refused(tmp_path: Path, mode: int) -> None:
    f = _key_file(tmp_path, KEY, mode)
    with pytest.raises(ValueError, match=rf"{f}: mode {mode:04o}: .*owner only \(chmod 600"):
        read_key_file(f)


def test_bad_keys_name_their_source(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=rf"^{tmp_path / 'mavlink.key'}: .*64 hex"):
        read_key_file(_key_file(tmp_path, "abc"))
    with pytest.raises(ValueError, match="cannot read the signing key"):
        read_key_file(tmp_path / "missing.key")
    with pytest.raises(ValueError, match=rf"^\${ENV_VAR}: "):
        signing_key_hex(_parse(), {ENV_VAR: "zz" * 32})
    with pytest.raises(ValueError, match="^--signing-key: "):
        signing_key_hex(_parse("--signing-key", "12"), {})


def test_up_gives_the_key_to_the_stand_in_and_the_bridge_in_their_environments(tmp_path: Path) -> None:
    stack = LocalStack(load_scenario("paper-4.2a"), tmp_path / "run", signing_key=KEY)
    for name, part in stack.parts.items():
        assert KEY not in " ".join(part.argv), name
    assert stack.parts["sitl"].env[ENV_VAR] == KEY and stack.parts["bridge"].env[ENV_VAR] == KEY
    assert ENV_VAR not in stack.parts["daemon"].env or not stack.parts["daemon"].env[ENV_VAR]


def test_up_without_a_key_clears_one_it_inherited(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(ENV_VAR, KEY)
    stack = LocalStack(load_scenario("paper-4.2a"), tmp_path / "run")
    assert stack.parts["sitl"].env[ENV_VAR] == "" and stack.parts["bridge"].env[ENV_VAR] == ""
