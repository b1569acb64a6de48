"""``--checkpoint hf:OWNER/REPO[/FILE][@REVISION]`` through the real huggingface_hub client, against a stand-in for the
hub on 127.0.0.1 (``HF_ENDPOINT``) that serves a tiny upstream-layout ``checkpoints.pth`` the way the hub does:
``HEAD``/``GET {endpoint}/{repo}/resolve/{revision}/{file}`` with ``X-Repo-Commit``, ``ETag`` and ``Content-Length``,
``Range`` requests answered 206, and 404s carrying the hub's ``X-Error-Code``.
"""

from __future__ import annotations

import hashlib
import http.server
import io
import logging
import re
import socket
import threading
from pathlib import Path

import jax
import numpy as np
import pytest

import goldens
from evict3r_jax import cli, pretrained, runner
from evict3r_jax import io as eio
from weights_convert import hub

pytest.importorskip("huggingface_hub")
# huggingface_hub's logger gets its stderr handler when this module is imported: now, under pytest's capture for
# the whole run, not inside one test's captured stderr (closed when that test ends: later warnings would fail).
hf_constants = pytest.importorskip("huggingface_hub.constants")
pytest.importorskip("huggingface_hub.utils.logging")
torch = pytest.importorskip("torch")

REPO, FILE = "lch01/StreamVGGT", "checkpoints.pth"
COMMIT = "0123456789abcdef0123456789abcdef01234567"
TOKEN = "hf_test_token"
RUN = ["run", "--example", "--example-frames", "2", "--size", "56", "--no-compilation-cache", "--preset", "tiny",
       "--log-level", "info"]


class FakeHub(http.server.ThreadingHTTPServer):
    """The hub's file-resolution endpoint for ``files`` {(repo, filename): bytes} at revision main (or COMMIT).

    ``cut``: None, or "once" (the next GET sends half the file and drops the connection; later ones are whole) or
    "always" (that, and every later GET answers 503)."""

    daemon_threads = True

    def __init__(self, files: dict):
        super().__init__(("127.0.0.1", 0), Handler)
        self.files = files
        self.requests: list[tuple[str, str, str | None, str | None]] = []   # (method, path, Range, Authorization)
        self.cut: str | None = None
        self.cuts = 0

    @property
    def endpoint(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}"

    def resolves(self) -> list:
        """The file requests (huggingface_hub also asks {endpoint}/api/agent-harnesses once a day)."""
        return [r for r in self.requests if "/resolve/" in r[1]]

    def gets(self) -> list:
        return [r for r in self.resolves() if r[0] == "GET"]


class Handler(http.server.BaseHTTPRequestHandler):
    server: FakeHub
    protocol_version = "HTTP/1.1"

    def log_message(self, *args):
        pass

    def do_HEAD(self):
        self._answer(body=False)

    def do_GET(self):
        self._answer(body=True)

    def _error(self, code: str, status: int = 404):
        self.send_response(status)
        self.send_header("X-Error-Code", code)
        self.send_header("X-Error-Message", code)
        if code == "EntryNotFound":
            self.send_header("X-Repo-Commit", COMMIT)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def _answer(self, body: bool):
        hub_ = self.server
        hub_.requests.append((self.command, self.path, self.headers.get("Range"), self.headers.get("Authorization")))
        match = re.fullmatch(r"/([^/]+/[^/]+)/resolve/([^/]+)/(.+)", self.path)
        if match is None:
            return self._error("RepoNotFound")
        repo, revision, filename = match.groups()
        if not any(key[0] == repo for key in hub_.files):
            return self._error("RepoNotFound")
        if revision not in ("main", COMMIT):
            return self._error("RevisionNotFound")
        if (repo, filename) not in hub_.files:
            return self._error("EntryNotFound")
        data = hub_.files[(repo, filename)]
        if body and hub_.cut == "always" and hub_.cuts:
            self.send_response(503)
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        start = 0
        ranged = self.headers.get("Range")
        if body and ranged:
            start = int(re.fullmatch(r"bytes=(\d+)-", ranged).group(1))
        self.send_response(206 if start else 200)
        self.send_header("X-Repo-Commit", COMMIT)
        self.send_header("ETag", f'"{hashlib.sha256(data).hexdigest()}"')   # an LFS file's ETag: its sha256
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Content-Length", str(len(data) - start))
        if start:
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        self.end_headers()
        if not body:
            return
        if hub_.cut and not hub_.cuts:
            hub_.cuts += 1
            self.wfile.write(data[start:start + (len(data) - start) // 2])
            self.wfile.flush()
            self.close_connection = True
            self.connection.shutdown(socket.SHUT_RDWR)
            return
        self.wfile.write(data[start:])


@pytest.fixture(scope="module")
def checkpoint_bytes() -> bytes:
    cfg, state_dict, _, _ = goldens.load("tiny_conv")
    assert cfg == runner.config_lib.tiny()
    buffer = io.BytesIO()
    torch.save({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state_dict.items()}, buffer)
    return buffer.getvalue()


@pytest.fixture()
def fake_hub(checkpoint_bytes, tmp_path, monkeypatch):
    server = FakeHub({(REPO, FILE): checkpoint_bytes})
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    monkeypatch.setenv("HF_ENDPOINT", server.endpoint)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("NO_PROXY", "127.0.0.1,localhost")
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("HF_TOKEN", raising=False)
    yield server
    server.shutdown()
    server.server_close()


def run_cli(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def conversions(cache: Path) -> list[Path]:
    return [p for p in cache.iterdir() if not p.name.startswith(".") and p.name != "xla"] if cache.exists() else []


def blobs(tmp_path: Path) -> list[Path]:
    folder = tmp_path / "hub" / f"models--{REPO.replace('/', '--')}" / "blobs"
    return sorted(folder.iterdir()) if folder.exists() else []


def test_hub_names_parse():
    assert hub.parse_hub_spec("hf:lch01/StreamVGGT") == hub.HubFile(REPO, FILE, "main")
    assert hub.parse_hub_spec("hf:a/b/sub/x.safetensors") == hub.HubFile("a/b", "sub/x.safetensors", "main")
    assert hub.parse_hub_spec("hf:a/b@v1.0") == hub.HubFile("a/b", FILE, "v1.0")
    assert hub.parse_hub_spec("hf:a/b/x.pth@abc") == hub.HubFile("a/b", "x.pth", "abc")
    assert hub.parse_hub_spec("hf:a/b@abc/x.pth") == hub.HubFile("a/b", "x.pth", "abc")
    for bad in ("hf:lch01", "hf:/b", "hf:a/@", "hf:a/b/x.pth@"):
        with pytest.raises(hub.HubError, match="--checkpoint"):
            hub.parse_hub_spec(bad)
    with pytest.raises(runner.RunError, match="not a torch file"):
        runner.resolve_config("hf:a/b/README.md")


def test_download_convert_run_then_cache_then_offline(capsys, caplog, tmp_path, fake_hub, checkpoint_bytes,
                                                      monkeypatch):
    monkeypatch.setenv("HF_TOKEN", TOKEN)
    cache = tmp_path / "cache"
    code, out, err = run_cli(capsys, *RUN, "--out", tmp_path / "out", "--checkpoint", "hf:lch01/StreamVGGT",
                             "--cache-dir", cache)
    assert code == 0, err
    assert f"downloading {FILE} of {REPO} (revision main) from {fake_hub.endpoint}" in err
    assert "converting" in err and "RANDOM" not in err
    assert len(fake_hub.gets()) == 1 and all(auth == f"Bearer {TOKEN}" for *_, auth in fake_hub.resolves())
    summary = eio.read_json(tmp_path / "out" / "summary.json")
    assert summary["completed"] and summary["model"]["checkpoint"] == "hf:lch01/StreamVGGT"
    assert summary["model"]["hub"]["downloaded"] is True and summary["model"]["conversion"]["mapped"] > 0
    assert summary["model"]["hub"]["etag"] == hashlib.sha256(checkpoint_bytes).hexdigest()
    assert [b.name for b in blobs(tmp_path)] == [hashlib.sha256(checkpoint_bytes).hexdigest()]
    assert len(conversions(cache)) == 1
    frame = eio.read_frame_npz(tmp_path / "out" / "frames" / "frame_0001.npz")
    assert np.isfinite(frame["depth"]).all()

    # The second time: one HEAD, no download, no conversion, and the log says so.
    with caplog.at_level(logging.INFO):
        loaded = runner.load_model("hf:lch01/StreamVGGT", "tiny", cache_dir=cache)
    assert len(fake_hub.gets()) == 1 and loaded.conversion is None and loaded.hub["downloaded"] is False
    assert "the hub cache's copy" in caplog.text and "(nothing downloaded)" in caplog.text
    assert "using the converted copy" in caplog.text and "(nothing converted)" in caplog.text
    # The same content under another name of it (the commit) is the same conversion.
    again = runner.load_model(f"hf:lch01/StreamVGGT@{COMMIT}", "tiny", cache_dir=cache)
    assert again.converted_dir == loaded.converted_dir and len(conversions(cache)) == 1

    # Offline after the download: not one request.
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    seen = len(fake_hub.resolves())
    code, out, err = run_cli(capsys, "convert", "hf:lch01/StreamVGGT", tmp_path / "ckpt", "--preset", "tiny")
    assert code == 0, err
    assert "HF_HUB_OFFLINE is set: nothing downloaded" in err and len(fake_hub.resolves()) == seen
    cfg, params = pretrained.load("hf:lch01/StreamVGGT", "tiny", cache_dir=cache)
    assert len(fake_hub.resolves()) == seen and cfg == runner.config_lib.tiny()
    ours = dict(jax.tree_util.tree_leaves_with_path(loaded.params))
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        np.testing.assert_array_equal(np.asarray(leaf), np.asarray(ours[path]))


@pytest.mark.parametrize("spec, named", [
    ("hf:nobody/Missing", ["nobody/Missing", "no repository"]),
    ("hf:lch01/StreamVGGT/other.pth", ["other.pth", REPO, "no file other.pth"]),
    ("hf:lch01/StreamVGGT@v9", [REPO, "no revision v9"]),
])
def test_missing_repo_file_or_revision_exits_2(capsys, tmp_path, fake_hub, spec, named):
    code, out, err = run_cli(capsys, *RUN, "--out", tmp_path / "out", "--checkpoint", spec,
                             "--cache-dir", tmp_path / "cache")
    assert code == 2 and "Traceback" not in err
    for text in [*named, "hf download", "--checkpoint PATH/"]:
        assert text in err, (text, err)
    assert not fake_hub.gets() and not (tmp_path / "out" / "frames").exists() and not conversions(tmp_path / "cache")


def test_connection_refused_exits_2_then_uses_a_cached_copy(capsys, tmp_path, fake_hub, monkeypatch):
    with socket.socket() as probe:   # a port nothing listens on
        probe.bind(("127.0.0.1", 0))
        closed = f"http://127.0.0.1:{probe.getsockname()[1]}"
    monkeypatch.setenv("HF_ENDPOINT", closed)
    code, out, err = run_cli(capsys, "convert", "hf:lch01/StreamVGGT", tmp_path / "ckpt", "--preset", "tiny")
    assert code == 2 and "Traceback" not in err
    for text in (f"cannot reach {closed}", "holds no copy", FILE, REPO, f"hf download {REPO} {FILE}"):
        assert text in err, (text, err)
    assert not (tmp_path / "ckpt").exists()

    monkeypatch.setenv("HF_ENDPOINT", fake_hub.endpoint)   # download once, then lose the network
    hub.download(hub.parse_hub_spec("hf:lch01/StreamVGGT"), progress=False)
    monkeypatch.setenv("HF_ENDPOINT", closed)
    fetched = hub.download(hub.parse_hub_spec("hf:lch01/StreamVGGT"), progress=False)
    assert fetched.offline and not fetched.downloaded and fetched.path.is_file()


def test_a_cut_download_is_resumed_or_never_converted(capsys, tmp_path, fake_hub, checkpoint_bytes, monkeypatch):
    # The client writes what it received in chunks of DOWNLOAD_CHUNK_SIZE (10 MiB): this file (1.6 MB) would be
    # fetched again from byte 0. Chunks of 64 KiB let it keep the part it had and resume with a Range request.
    monkeypatch.setattr(hf_constants, "DOWNLOAD_CHUNK_SIZE", 64 * 1024)
    cache = tmp_path / "cache"
    fake_hub.cut = "always"   # half the file, then the connection drops, then the hub fails
    code, out, err = run_cli(capsys, "convert", "hf:lch01/StreamVGGT", tmp_path / "ckpt", "--preset", "tiny")
    assert code == 2 and "Traceback" not in err
    assert "download of checkpoints.pth of lch01/StreamVGGT" in err and "failed" in err and "hf download" in err
    assert not (tmp_path / "ckpt").exists() and blobs(tmp_path) == []   # no half file kept, none converted
    with pytest.raises(runner.RunError, match="failed"):
        runner.load_model("hf:lch01/StreamVGGT", "tiny", cache_dir=cache)
    assert not conversions(cache) and blobs(tmp_path) == []

    fake_hub.cut, fake_hub.cuts = "once", 0   # the connection drops once: the client resumes with a Range request
    gets = len(fake_hub.gets())
    loaded = runner.load_model("hf:lch01/StreamVGGT", "tiny", cache_dir=cache)
    resumed = fake_hub.gets()[gets:]
    assert len(resumed) == 2 and resumed[0][2] is None
    kept = int(re.fullmatch(r"bytes=(\d+)-", resumed[1][2]).group(1))   # whole chunks of the half that came
    assert 0 < kept <= len(checkpoint_bytes) // 2
    assert loaded.hub["downloaded"] and loaded.conversion["mapped"] > 0
    assert blobs(tmp_path)[0].read_bytes() == checkpoint_bytes
