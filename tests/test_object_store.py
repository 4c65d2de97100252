"""The store on object storage: every command against ``s3://`` on a local S3 endpoint
(moto's server, started once per test session on 127.0.0.1), and an endpoint that stops in
the middle of a commit. Credentials and the endpoint come from the environment only, as
docs/store.md says."""

from __future__ import annotations

import hashlib
import logging
import os
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import _recordings as rec
import polars as pl
import pytest
from polars.testing import assert_frame_equal

from scpipeline.ingest.pipeline import ingest
from scpipeline.replay import replay
from scpipeline.store import Store

REPO = Path(__file__).resolve().parents[1]
#: What delta-rs and polars read to reach the endpoint (docs/store.md, Object storage).
AWS = {
    "AWS_ACCESS_KEY_ID": "test",
    "AWS_SECRET_ACCESS_KEY": "test",
    "AWS_REGION": "us-east-1",
    "AWS_ALLOW_HTTP": "true",
}


def _conditional_writes_made_atomic() -> Any:
    """Make moto's conditional writes (``If-None-Match: *``, ``If-Match``) atomic, as S3's
    are; returns what undoes it.

    Concurrent writers of one Delta table rely on the put-if-absent of the next log entry
    (docs/store.md, Object storage). moto's threaded server checks the condition and then
    writes, in two steps, so two requests served at once can both pass the check and the
    second overwrites the first's commit (measured under load: 3 of 200 rounds of four
    concurrent put-if-absent of one key had two successes; none with this lock). The
    lock serialises the conditional requests only: the endpoint then keeps the contract a
    real S3 service keeps."""
    from moto.s3.responses import S3Response

    lock = threading.Lock()
    saved = {name: getattr(S3Response, name) for name in ("put_object", "_key_response_post")}

    def serialised(method: Any) -> Any:
        def call(self: Any, *args: Any, **kwargs: Any) -> Any:
            if self.headers.get("If-None-Match") or self.headers.get("If-Match"):
                with lock:
                    return method(self, *args, **kwargs)
            return method(self, *args, **kwargs)

        return call

    def undo() -> None:
        for name, method in saved.items():
            setattr(S3Response, name, method)

    for name, method in saved.items():
        setattr(S3Response, name, serialised(method))
    return undo


class _S3Server:
    """moto's S3 application served by werkzeug's threaded server in a thread of this
    process, on ``port`` of 127.0.0.1 (0: a free one). moto's own threaded server serves
    every AWS service and finds the one a request is for by listing moto's package folder
    and matching the host against each service's URLs, per request: about a quarter of
    the server's time in these tests (profiled); only S3 is asked for here."""

    def __init__(self, app: Any, port: int) -> None:
        from moto.moto_server.werkzeug_app import MotoRequestHandler
        from werkzeug.serving import make_server

        self._server = make_server(
            "127.0.0.1", port, app, threaded=True, request_handler=MotoRequestHandler
        )
        self.port = int(self._server.server_address[1])
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()  # the port is free to start again on
        self._thread.join()


class Endpoint:
    """moto's S3 server in a thread of this process (:class:`_S3Server`): its buckets
    live in this process's memory, so the server can stop and start again on its port with
    them intact; its conditional writes are atomic (:func:`_conditional_writes_made_atomic`)."""

    def __init__(self) -> None:
        from moto.moto_server.werkzeug_app import create_backend_app

        logging.getLogger("werkzeug").setLevel(logging.WARNING)  # a line per request
        self.undo = _conditional_writes_made_atomic()

        self._app = create_backend_app("s3")
        self._server = _S3Server(self._app, 0)
        self.port = self._server.port
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {**AWS, "AWS_ENDPOINT_URL": self.url}
        self.running = True

    def stop(self) -> None:
        if self.running:
            self._server.stop()
            self.running = False

    def start(self) -> None:
        if not self.running:
            self._server = _S3Server(self._app, self.port)
            self.running = True

    def bucket(self, name: str) -> str:
        """A new bucket for one test (named after it)."""
        import boto3

        bucket = "t-" + hashlib.sha256(name.encode()).hexdigest()[:16]
        boto3.client("s3", endpoint_url=self.url, **_boto(self.env)).create_bucket(Bucket=bucket)
        return bucket


def _boto(env: dict[str, str]) -> dict[str, Any]:
    return {
        "region_name": env["AWS_REGION"],
        "aws_access_key_id": env["AWS_ACCESS_KEY_ID"],
        "aws_secret_access_key": env["AWS_SECRET_ACCESS_KEY"],
    }


@pytest.fixture(scope="session")
def endpoint() -> Iterator[Endpoint]:
    try:
        server = Endpoint()
    except Exception as exc:  # moto missing, or no loopback socket
        pytest.skip(f"moto's S3 server cannot start here: {type(exc).__name__}: {exc}")
    yield server
    server.stop()
    server.undo()


@pytest.fixture
def s3(endpoint: Endpoint, request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """``s3://BUCKET`` of a new bucket; this process reaches it through the environment."""
    endpoint.start()
    for name, value in endpoint.env.items():
        monkeypatch.setenv(name, value)
    return f"s3://{endpoint.bucket(request.node.nodeid)}"


@pytest.fixture(scope="module")
def raw(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two recordings (three episodes each) in one folder."""
    folder = tmp_path_factory.mktemp("raw")
    return [
        rec.write_session(rec.build_session(), folder, "mcap"),
        rec.write_session(rec.build_session("S02-1", "S02", seed=4), folder, "mcap"),
    ]


def scpipe(
    endpoint: Endpoint, *args: str, wait: bool = True, prelude: str = ""
) -> subprocess.Popen[str]:
    """``scpipe ARGS`` in a new process that reaches the endpoint through its environment;
    ``prelude``: Python run before the command (e.g. a crash hook)."""
    env = {**os.environ, **endpoint.env, "PYTHONPATH": str(REPO)}
    code = textwrap.dedent(prelude) + "\nfrom scpipeline.app.cli import main\nmain()\n"
    proc = subprocess.Popen(
        [sys.executable, "-c", code, *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    if wait:
        proc.wait(timeout=600)
    return proc


def done(proc: subprocess.Popen[str]) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=600)
    return proc.returncode, out, err


def content(store: str | Path, table: str, key: list[str]) -> pl.DataFrame:
    """A table's rows in a fixed order (parts may differ, e.g. two shards against one)."""
    return Store(store).read(table).sort(key)


def _race(clients: list[Any], bucket: str, key: str) -> tuple[list[int], list[str]]:
    """Each client puts ``key`` if absent, all at once: who won, and the others' error codes."""
    from botocore.exceptions import ClientError

    won: list[int] = []
    refused: list[str] = []
    start = threading.Barrier(len(clients))

    def put(i: int) -> None:
        start.wait()
        try:
            clients[i].put_object(Bucket=bucket, Key=key, Body=b"%d" % i, IfNoneMatch="*")
            won.append(i)
        except ClientError as exc:
            refused.append(str(exc.response["Error"]["Code"]))

    threads = [threading.Thread(target=put, args=(i,)) for i in range(len(clients))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return won, refused


def test_the_endpoint_keeps_put_if_absent_under_concurrent_writers(endpoint: Endpoint) -> None:
    """What concurrent Delta writers rely on: of writers racing to create one key, exactly one
    succeeds, the others are told the precondition failed, and the key holds the winner's."""
    import boto3
    from botocore.config import Config

    endpoint.start()
    bucket = endpoint.bucket("put-if-absent")
    once = Config(retries={"max_attempts": 1})
    clients = [
        boto3.client("s3", endpoint_url=endpoint.url, config=once, **_boto(endpoint.env))
        for _ in range(4)
    ]
    for round_ in range(40):
        key = f"_delta_log/{round_:020d}.json"
        won, refused = _race(clients, bucket, key)
        assert len(won) == 1 and refused == ["PreconditionFailed"] * 3, (round_, won, refused)
        body = clients[0].get_object(Bucket=bucket, Key=key)["Body"].read()
        assert body == b"%d" % won[0]


def test_a_store_on_s3_round_trips(s3: str) -> None:
    store = Store.create(f"{s3}/store")
    frame = rec_frame()
    store.write_part("a", {"samples": frame})
    store.write_part("b", {"samples": frame.head(5)})
    assert Store(f"{s3}/store").read("samples").height == frame.height + 5
    assert Store.exists(f"{s3}/store") and not Store.exists(f"{s3}/none")
    assert Store(f"{s3}/store").snapshot(as_of=1).read("samples").equals(frame)


def rec_frame() -> pl.DataFrame:
    from scpipeline.contract import tables

    return tables.table("samples").frame([{"episode_id": f"e/{k % 5}", "k": k} for k in range(30)])


@pytest.mark.slow
def test_every_command_runs_against_s3_as_on_a_folder(
    endpoint: Endpoint, s3: str, raw: list[Path], tmp_path: Path
) -> None:
    local, two_workers, concurrent = tmp_path / "local", f"{s3}/workers", f"{s3}/concurrent"
    folder = str(raw[0].parent)
    # The reference: the same steps on a folder, in this process.
    assert ingest([raw[0].parent], local).exit_code == 0
    replay(local)
    # ingest with two workers; two ingests at once into another store
    code, out, err = done(
        scpipe(endpoint, "ingest", folder, "--store", two_workers, "--workers", "2")
    )
    assert code == 0, out + err
    both = [scpipe(endpoint, "ingest", str(f), "--store", concurrent, wait=False) for f in raw]
    for proc in both:
        code, out, err = done(proc)
        assert code == 0, out + err
    episodes = content(local, "episodes", ["episode_id"])
    assert episodes.height == 6
    for store in (two_workers, concurrent):
        assert_frame_equal(content(store, "episodes", ["episode_id"]), episodes)
        assert_frame_equal(
            content(store, "samples", ["episode_id", "k"]),
            content(local, "samples", ["episode_id", "k"]),
        )
    # two replay shards at once
    before_replays = Store(two_workers).manifest()["generation"]
    shards = [
        scpipe(endpoint, "replay", "--store", two_workers, "--shard", s, wait=False)
        for s in ("0/2", "1/2")
    ]
    for proc in shards:
        code, out, err = done(proc)
        assert code == 0, out + err
    key = ["episode_id", "algorithm", "hv_mode"]
    replays = content(local, "replays", key)
    assert replays.height == 36
    shared = content(two_workers, "replays", key)
    # log_txn names the write of the store's own log part a replay read: all else is equal
    assert_frame_equal(shared.drop("log_txn"), replays.drop("log_txn"))
    assert shared["log_txn"].null_count() == 0
    # the report, now and as of the generation before the replays (its provenance: the
    # versions it read)
    # (the sections that read the episodes and the replays: the rest draws what they read)
    now = ["--section", "data", "--section", "counterfactuals"]
    then = ["--as-of", str(before_replays), "--section", "provenance"]
    for out_dir, extra in (("now", now), ("then", then)):
        code, out, err = done(
            scpipe(
                endpoint, "report", "--store", two_workers, "--out", str(tmp_path / out_dir), *extra
            )
        )
        assert code == 0, out + err
        assert (tmp_path / out_dir / "index.html").is_file()
    versions = pl.read_csv(tmp_path / "then" / "tables" / "store_versions.csv")
    assert str(before_replays) in versions.to_pandas().astype(str).to_numpy().ravel().tolist()
    # vacuum keeps every committed row
    code, out, err = done(scpipe(endpoint, "store", "vacuum", "--store", two_workers))
    assert code == 0, out + err
    assert_frame_equal(content(two_workers, "replays", key), shared)


STOP_AT_COMMIT = """
import os, pathlib, time
from scpipeline.store import hooks

reached, resume = pathlib.Path(os.environ["REACHED"]), pathlib.Path(os.environ["RESUME"])

def stop_here(point):
    # All rows are appended: the part's commit comes next. Wait till the endpoint is down.
    if point == "appended" and not reached.exists():
        reached.touch()
        while not resume.exists():
            time.sleep(0.05)

hooks.set_crash_hook(stop_here)
"""


@pytest.mark.slow
def test_an_endpoint_stopped_in_a_commit_is_one_line_and_a_rerun_completes(
    endpoint: Endpoint, s3: str, raw: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = f"{s3}/store"
    assert done(scpipe(endpoint, "ingest", str(raw[0]), "--store", store))[0] == 0
    reached, resume = tmp_path / "reached", tmp_path / "resume"
    monkeypatch.setitem(endpoint.env, "REACHED", str(reached))
    monkeypatch.setitem(endpoint.env, "RESUME", str(resume))
    proc = scpipe(endpoint, "replay", "--store", store, wait=False, prelude=STOP_AT_COMMIT)
    try:
        while not reached.exists() and proc.poll() is None:  # until the hook is reached
            time.sleep(0.05)
        assert reached.exists(), done(proc)
        endpoint.stop()
        resume.touch()
        code, out, err = done(proc)
    finally:
        endpoint.start()
    assert code == 2, out + err
    errors = [x for x in err.splitlines() if x.startswith("error:")]
    assert len(errors) == 1 and "cannot commit part 'replay:0/1'" in errors[0], err
    assert "panicked" not in err and "Traceback" not in err, err
    noise = [x for x in err.splitlines() if x and not x.startswith(("error:", "replay "))]
    assert noise == [], err
    assert "replays" not in Store(store).tables()  # nothing of the write is visible
    # The same command again completes the store.
    code, out, err = done(scpipe(endpoint, "replay", "--store", store))
    assert code == 0, out + err
    assert Store(store).read("replays").height == 18
    code, out, err = done(
        scpipe(endpoint, "store", "vacuum", "--store", store, "--leftover-hours", "0")
    )
    assert code == 0, out + err
    assert "replays: removed the rows of 1 uncommitted write(s)" in out  # the failed one's
    assert Store(store).read("replays").height == 18
