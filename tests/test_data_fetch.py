"""``linesam data``: download from a local HTTP server, verify, cache; then the marina on it.

The server tests serve the SYNTHETIC mission (``linesam data synth``) under a registry entry
whose hashes are those of its files, so they run without the real logs; the registry's own
hashes are checked against the real logs when they are at hand."""

import dataclasses
import functools
import hashlib
import http.server
import json
import shutil
import socket
import subprocess
import threading
import time
import zipfile

import pytest

from conftest import REAL_LOGS_REASON, real_marina_folder, synthetic_marina_folder
from linesam.cli import main
from linesam.datasets import fetch as FE

NAV = [f for f in FE.STPERE.files if f.required]


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *a):
        pass


@pytest.fixture
def server(tmp_path):
    """An HTTP server on 127.0.0.1 serving the folder ``root`` (filled by the test)."""
    root = tmp_path / "www"
    root.mkdir()
    httpd = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), functools.partial(_Quiet, directory=str(root)))
    t = threading.Thread(target=httpd.serve_forever, daemon=True)
    t.start()
    yield root, f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()
    httpd.server_close()


@pytest.fixture
def synthetic_registry(monkeypatch):
    """The ``stpere`` entry replaced by one for the synthetic mission's files (their sizes and
    SHA-256; the optional sonar log by a git blob id no file has); yields its folder."""
    folder = synthetic_marina_folder()
    files = tuple(FE.DataFile(f.name, (folder / f.name).stat().st_size,
                              FE.sha256(folder / f.name)) for f in NAV)
    ds = dataclasses.replace(FE.STPERE, files=(*files, FE.STPERE.files[-1]))
    monkeypatch.setitem(FE.DATASETS, "stpere", ds)
    return folder


def _parts(folder):
    """Every file under ``folder`` whose name says it is a partial download."""
    return [p for p in folder.rglob("*") if ".part" in p.name or p.name.startswith(".")]


def test_git_blob_id_matches_git(tmp_path):
    p = tmp_path / "x.log"
    p.write_bytes(b"% header\r\n1 2 3\r\n" * 100)
    expect = hashlib.sha1(b"blob %d\0" % p.stat().st_size + p.read_bytes()).hexdigest()
    assert FE.git_blob_id(p) == expect
    if shutil.which("git"):
        out = subprocess.run(["git", "hash-object", str(p)], capture_output=True, text=True)
        assert out.stdout.strip() == expect


def test_registry_hashes_are_those_of_the_real_logs():
    real = real_marina_folder()
    if real is None:
        pytest.skip(REAL_LOGS_REASON)
    for f in NAV:
        assert FE.verify(f, real / f.name), f.name
    assert len(NAV) == 5 and FE.STPERE.files[-1].git_blob.startswith("e221ffe8")


def test_fetch_from_server_then_marina_end_to_end(server, synthetic_registry, tmp_path,
                                                   monkeypatch, capsys):
    root, url = server
    for f in NAV:
        shutil.copy(synthetic_registry / f.name, root / f.name)
    (root / "_040825_1735_IS.log").write_text("% not the real sonar log\n")  # wrong blob id
    data = tmp_path / "cache"
    monkeypatch.setenv("LINESAM_DATA", str(data))
    monkeypatch.setenv("LINESAM_DATA_URL", url)
    assert main(["data", "fetch", "stpere", "--quiet"]) == 0
    folder = data / "stpere"
    assert sorted(p.name for p in folder.iterdir()) == sorted(f.name for f in NAV)
    assert main(["data", "path", "stpere"]) == 0
    assert capsys.readouterr().out.strip() == str(folder)
    assert main(["data", "list"]) == 0
    out = capsys.readouterr().out
    assert "5/6 files" in out and "missing  _040825_1735_IS.log" in out

    # second fetch: nothing downloaded (the server is emptied)
    for p in root.iterdir():
        p.unlink()
    assert main(["data", "fetch", "stpere", "--quiet"]) == 0

    # the marina without --data or --simulate-sonar wants the recorded sonar log
    assert main(["marina", "--out", str(tmp_path / "m0"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no recorded sonar log" in err and "--simulate-sonar" in err
    out = tmp_path / "m"
    code = main(["marina", "--simulate-sonar", "--backends", "dr,ekf", "--max-steps", "8",
                 "--out", str(out), "--quiet"])
    assert code == 0
    res = json.loads((out / "results.json").read_text())
    assert res["steps"] == 8 and set(res["backends"]) == {"dr", "ekf"}
    assert (out / "report.md").stat().st_size > 500 and (out / "report.html").exists()

    # a folder with a sonar log (here the simulated one) runs without --simulate-sonar, the
    # log's format checked once (stamp beside it)
    rec = tmp_path / "rec"
    rec.mkdir()
    for f in [*NAV, FE.STPERE.files[-1]]:
        src = (folder if f.required else out) / f.name
        (rec / f.name).symlink_to(src)
    out2 = tmp_path / "m2"
    assert main(["marina", "--nav", str(rec), "--backends", "dr", "--max-steps", "4", "--out",
                 str(out2), "--quiet"]) == 0
    assert json.loads((out2 / "results.json").read_text())["sonar"] == "recorded"
    assert (rec / "_040825_1735_IS.log.checked").exists()


def test_corrupt_mirror_file_falls_back_to_publisher_archive(server, synthetic_registry,
                                                              tmp_path, capsys, monkeypatch):
    root, url = server
    for f in NAV:
        shutil.copy(synthetic_registry / f.name, root / f.name)
    dgps = root / "_040825_1735_DGPS.log"
    good = dgps.read_bytes()
    dgps.write_bytes(good[:-10] + b"0000000000")  # the mirror's copy is damaged
    with zipfile.ZipFile(root / "StPereDataset.zip", "w") as z:
        z.writestr("StPereDataset/logs/_040825_1735_DGPS.log", good)
    data = tmp_path / "d"
    monkeypatch.setenv("LINESAM_DATA_URL", url)
    st = FE.fetch("stpere", data, progress=False, log=print)
    log = capsys.readouterr().out
    assert "hash mismatch" in log and "_040825_1735_DGPS.log: extracted and verified" in log
    assert all(st[f.name] == "ok" for f in NAV)
    assert (data / "stpere" / "_040825_1735_DGPS.log").read_bytes() == good
    assert _parts(data) == []


def _fetch_error(argv, capsys):
    """Run ``linesam data fetch``; assert exit 2, nothing on stdout with --quiet, one line on
    stderr naming the remedies; return that line and the seconds it took."""
    t0 = time.monotonic()
    code = main(argv)
    took = time.monotonic() - t0
    cap = capsys.readouterr()
    assert code == 2, cap.err
    assert cap.err.count("\n") == 1 and "Traceback" not in cap.err
    if "--quiet" in argv:
        assert cap.out == ""
    err = cap.err
    assert "LINESAM_DATA_URL" in err and "linesam data synth stpere DIR" in err
    return err, took


def test_nothing_served_is_a_one_line_error_naming_the_remedies(server, tmp_path, monkeypatch,
                                                                 capsys):
    _root, url = server
    monkeypatch.setenv("LINESAM_DATA_URL", url)
    data = tmp_path / "d"
    err, _ = _fetch_error(["data", "fetch", "stpere", "--quiet", "--data-dir", str(data)],
                          capsys)
    assert "5 file(s) not downloaded" in err and "HTTP 404" in err  # --quiet still says why
    assert f"copy the files into {data / 'stpere'}" in err
    assert not list((data / "stpere").iterdir())


class _Slow(http.server.BaseHTTPRequestHandler):
    """``mode`` "trickle": a body (no length: until the connection closes) sent a byte every
    0.1 s; "stall": 10 bytes, then nothing; both until ``stop`` is set."""

    mode = "trickle"
    stop: threading.Event

    def log_message(self, *a):
        pass

    def do_GET(self):
        self.send_response(200)
        self.end_headers()
        if self.mode == "stall":
            self.wfile.write(b"x" * 10)
            self.wfile.flush()
            self.stop.wait(30)
            return
        while not self.stop.is_set():
            try:
                self.wfile.write(b"x")
                self.wfile.flush()
            except OSError:
                return
            self.stop.wait(0.1)


@pytest.fixture
def slow_server():
    """A server whose answers trickle or stall (``_Slow``); yields ``(set_mode, url)``."""
    stop = threading.Event()
    handler = type("H", (_Slow,), {"stop": stop})
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    httpd.daemon_threads = True
    threading.Thread(target=httpd.serve_forever, daemon=True).start()

    def set_mode(mode):
        handler.mode = mode

    yield set_mode, f"http://127.0.0.1:{httpd.server_address[1]}"
    stop.set()
    httpd.shutdown()
    httpd.server_close()


@pytest.fixture
def mute_server():
    """A socket that accepts connections and never answers; yields ``(url, accepted)``."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(16)
    sock.settimeout(0.2)
    accepted, stop = [], threading.Event()

    def serve():
        while not stop.is_set():
            try:
                conn, _ = sock.accept()
            except OSError:
                continue
            accepted.append(conn)  # held open, never read from or written to

    threading.Thread(target=serve, daemon=True).start()
    yield f"http://127.0.0.1:{sock.getsockname()[1]}", accepted
    stop.set()
    for c in accepted:
        c.close()
    sock.close()


def test_trickling_server_hits_the_overall_timeout(slow_server, tmp_path, monkeypatch, capsys):
    set_mode, url = slow_server
    set_mode("trickle")  # progress every 0.1 s: never a stall, so only the overall timeout ends it
    monkeypatch.setenv("LINESAM_DATA_URL", url)
    data = tmp_path / "d"
    err, took = _fetch_error(["data", "fetch", "stpere", "--quiet", "--data-dir", str(data),
                              "--stall-timeout", "2", "--timeout", "1.5"], capsys)
    assert "overall timeout reached" in err
    assert 1.4 < took < 6.0, took
    assert _parts(data) == [] and not list((data / "stpere").iterdir())


def test_stalled_download_fails_after_the_stall_timeout(slow_server, tmp_path, monkeypatch,
                                                        capsys):
    set_mode, url = slow_server
    set_mode("stall")  # 10 bytes, then no progress
    monkeypatch.setenv("LINESAM_DATA_URL", url)
    data = tmp_path / "d"
    err, took = _fetch_error(["data", "fetch", "stpere", "--data-dir", str(data),
                              "--stall-timeout", "0.5"], capsys)
    assert "no data for 0.5 s (stall timeout)" in err
    assert took < 4.0, took  # the host's other files and the archive are not tried
    assert _parts(data) == [] and not list((data / "stpere").iterdir())


def test_server_that_never_answers(mute_server, tmp_path, monkeypatch, capsys):
    url, accepted = mute_server
    monkeypatch.setenv("LINESAM_DATA_URL", url)
    data = tmp_path / "d"
    err, took = _fetch_error(["data", "fetch", "stpere", "--quiet", "--data-dir", str(data),
                              "--stall-timeout", "0.5"], capsys)
    assert "no data for 0.5 s (stall timeout)" in err and "127.0.0.1" in err
    assert 0.4 < took < 4.0, took
    assert len(accepted) == 1  # one attempt: the host is not answering
    assert _parts(data) == []


def test_unreachable_host_and_bad_timeouts(tmp_path, monkeypatch, capsys):
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv("LINESAM_DATA_URL", f"http://127.0.0.1:{port}")
    err, took = _fetch_error(["data", "fetch", "stpere", "--quiet", "--data-dir",
                              str(tmp_path / "d")], capsys)
    assert "connection refused" in err and took < 5.0
    for flag in ("--timeout", "--stall-timeout"):
        assert main(["data", "fetch", "stpere", flag, "0", "--data-dir", str(tmp_path)]) == 2
        assert f"{flag} must be a positive number" in capsys.readouterr().err


def test_sonar_log_format_checked_once(tmp_path):
    p = tmp_path / "_040825_1735_IS.log"
    p.write_text("% head\n" + "".join(f"{1.0 + i} {i} 0.1 " + " ".join(["7"] * 4) + "\n"
                                      for i in range(5)))
    FE.check_sonar_log(p, 4)
    assert (tmp_path / (p.name + ".checked")).exists()
    bad = tmp_path / "b" / p.name
    bad.parent.mkdir()
    bad.write_text("1 2 0.1 7 7 x5 7\n")
    from linesam.errors import InputError

    with pytest.raises(InputError, match=r":1: field bin3: not an integer"):
        FE.check_sonar_log(bad, 4)
    assert not (bad.parent / (p.name + ".checked")).exists()


def test_unknown_dataset_and_data_dir_override(tmp_path, capsys, monkeypatch):
    assert main(["data", "path", "nope"]) == 2
    err = capsys.readouterr().err
    assert "unknown dataset 'nope'" in err and "stpere" in err and err.count("\n") == 1
    monkeypatch.setenv("LINESAM_DATA", str(tmp_path / "env"))
    assert main(["data", "path", "stpere", "--data-dir", str(tmp_path / "flag")]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "flag" / "stpere")
    monkeypatch.delenv("LINESAM_DATA")
    assert main(["data", "path", "stpere"]) == 0
    default = capsys.readouterr().out.strip()
    assert default.endswith("stpere") and "linesam" in default


def test_a_file_larger_than_registered_is_not_downloaded(server, synthetic_registry, tmp_path,
                                                         monkeypatch, capsys):
    root, url = server
    for f in NAV:
        shutil.copy(synthetic_registry / f.name, root / f.name)
    setup = root / "_040825_1735_SETUP.log"
    size = setup.stat().st_size
    setup.write_bytes(b"x" * (size + 100))  # Content-Length says more than the registry
    monkeypatch.setenv("LINESAM_DATA_URL", url)
    data = tmp_path / "d"
    err, _ = _fetch_error(["data", "fetch", "stpere", "--quiet", "--data-dir", str(data)], capsys)
    assert f"{size + 100} bytes offered, {size} expected" in err and "1 file(s)" in err
    assert not (data / "stpere" / setup.name).exists() and _parts(data) == []
    assert (data / "stpere" / "_040825_1735_DGPS.log").exists()  # the others are kept
