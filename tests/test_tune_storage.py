"""The study storage: --storage parsing with every secret hidden, and what a tune writes with it."""

from __future__ import annotations

import json
import logging
import uuid
from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc import tune
from dancempc.cli import main

DATA = Path(__file__).resolve().parent / "data"
SECRET = "Zq9PW"


@pytest.mark.parametrize(
    ("url", "password", "host"),
    [
        (f"postgresql://:{SECRET}@db-host/tune", SECRET, "db-host"),  # empty user
        (f"postgresql://tuner@db-host:5432/tune?password={SECRET}", None, "db-host"),
        (f"postgresql://tuner:{SECRET}@x@db-host/tune", f"{SECRET}@x", "db-host"),  # unencoded @
        (f"postgresql://tuner:a@{SECRET}@b@db-host/tune", f"a@{SECRET}@b", "db-host"),
        (f"mysql+pymysql://tuner:{SECRET}%40x@db-host/tune", f"{SECRET}@x", "db-host"),  # encoded
        (
            f"postgresql://tuner:{SECRET}@db-host/tune?sslpassword={SECRET}2&connect_timeout=3",
            None,
            "",
        ),
    ],
    ids=["empty-user", "query-password", "unencoded-at", "two-unencoded-at", "encoded", "ssl"],
)
def test_a_storage_url_is_rendered_with_every_secret_hidden(url, password, host):
    """str/repr/redact never show the password (userinfo or query); the driver still gets it."""
    location = tune.parse_storage(url)
    for shown in (str(location), repr(location), location.redact(f"failed: {url}")):
        assert SECRET not in shown, shown
        assert "***" in shown
    assert location.url is not None
    if password is not None:
        assert location.url.password == password
    if host:
        assert location.url.host == host
    if "connect_timeout" in url:
        assert "connect_timeout=3" in str(location)  # other parameters stay visible
    from sqlalchemy.engine import make_url

    reparsed = make_url(location.engine_url())  # what the driver receives: the same secrets
    assert reparsed.password == location.url.password
    assert reparsed.host == location.url.host
    assert dict(reparsed.query) == dict(location.url.query)


@settings(max_examples=200, deadline=None)
@given(
    st.text(
        alphabet=st.characters(min_codepoint=33, max_codepoint=126, exclude_characters="%"),
        min_size=0,
        max_size=24,
    ),
    st.sampled_from(["tuner", ""]),
)
def test_any_unencoded_password_is_parsed_whole_and_never_shown(rest, user):
    """Any printable password (':', '/', '?', '@' included) reaches the driver and is hidden."""
    password = SECRET + rest
    location = tune.parse_storage(f"postgresql://{user}:{password}@db-host:5432/tune")
    assert location.url is not None
    assert location.url.password == password
    assert location.url.host == "db-host"
    assert SECRET not in str(location)
    assert SECRET not in location.redact(f"could not connect with {password}")


def test_an_unparsable_storage_url_is_refused_without_its_password(capsys):
    with pytest.raises(tune.TuneStorageError) as info:
        tune.parse_storage(f"no such scheme://tuner:{SECRET}@db-host/tune")
    assert SECRET not in str(info.value)
    assert "not an SQLAlchemy URL" in str(info.value)


def _spec(tmp_path: Path, **changes: object) -> Path:
    data = yaml.safe_load((DATA / "tune_small.yaml").read_text())
    data["experiments"] = [{"path": str((DATA / "../../experiments/ccl_push.yaml").resolve())}]
    data.update(changes)
    path = tmp_path / f"spec-{uuid.uuid4().hex[:6]}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.mark.parametrize(
    "url",
    [
        f"postgresql://:{SECRET}@127.0.0.1:9/tune",
        f"postgresql://tuner@127.0.0.1:9/tune?password={SECRET}",
        f"postgresql://tuner:{SECRET}@x@127.0.0.1:9/tune",
    ],
    ids=["empty-user", "query-password", "unencoded-at"],
)
def test_an_unreachable_storage_fails_with_exit_2_and_no_secret_anywhere(
    tmp_path, capfd, caplog, url
):
    """Exit 2 naming the storage; the password is in neither stdout, stderr nor the log."""
    pytest.importorskip("psycopg2")
    caplog.set_level(logging.DEBUG)
    out = tmp_path / "tune"
    assert (
        main(["-v", "-v", "tune", str(_spec(tmp_path)), "--out", str(out), "--storage", url]) == 2
    )
    captured = capfd.readouterr()
    assert "cannot open the study storage postgresql" in captured.err
    for text in (captured.out, captured.err, caplog.text):
        assert SECRET not in text
    assert "Traceback" not in captured.err


def test_a_tune_writes_no_secret_into_its_output_files(tmp_path, capfd, caplog):
    """A storage URL with ?password=: summary.json, trials.csv and the rest never hold it."""
    caplog.set_level(logging.DEBUG)
    out = tmp_path / "tune"
    url = f"sqlite:///{tmp_path / 'study.db'}?password={SECRET}"
    spec = _spec(tmp_path, n_trials=2)
    assert main(["-v", "tune", str(spec), "--out", str(out), "--storage", url]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["storage"].endswith("?password=***")
    assert summary["counts"]["COMPLETE"] == 2
    captured = capfd.readouterr()
    for text in (captured.out, captured.err, caplog.text):
        assert SECRET not in text
    written = [p for p in out.rglob("*") if p.is_file()]
    assert {p.name for p in written} >= {"summary.json", "trials.csv", "best.yaml"}
    for path in written:
        assert SECRET.encode() not in path.read_bytes(), path
