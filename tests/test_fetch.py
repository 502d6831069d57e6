"""``service.fetch.fetch_cmu`` against a real HTTP server on 127.0.0.1.

The archives are built here from real clips of ``LOWDIM_MOCAP_DIR``, laid out like GitHub's
archive of una-dinosauria/cmu-mocap (one top-level ``cmu-mocap-master/`` folder), then
damaged or salted with hostile members one way at a time.
"""

from __future__ import annotations

import functools
import hashlib
import http.server
import io
import json
import stat
import struct
import sys
import threading
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from service.fetch import FetchError, FetchReport, fetch_cmu
from solver import read_bvh

TOP = "cmu-mocap-master"
FOLDERS = ("jump_forward", "run")
MOVED = "/moved/"


class _Handler(http.server.SimpleHTTPRequestHandler):
    """Serves a folder; ``.../moved/NAME`` answers 302 to ``.../NAME``, as GitHub redirects
    archive downloads to codeload.github.com."""

    def do_GET(self) -> None:
        if MOVED in self.path:
            self.send_response(302)
            self.send_header("Location", self.path.replace(MOVED, "/", 1))
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        super().do_GET()

    def log_message(self, format: str, *args: object) -> None:
        """Keep the test output free of access logs."""


class _QuietServer(http.server.ThreadingHTTPServer):
    def handle_error(self, request: Any, client_address: Any) -> None:
        """A client hanging up mid-answer (the size-limit tests do) is no server error."""
        if isinstance(sys.exc_info()[1], ConnectionError):
            return
        super().handle_error(request, client_address)


@dataclass(frozen=True)
class Server:
    """A running HTTP server over ``root``."""

    root: Path
    base: str

    def publish(self, name: str, data: bytes) -> str:
        """Serve ``data`` as ``name``; returns its URL."""
        (self.root / name).write_bytes(data)
        return f"{self.base}/{name}"


@pytest.fixture(scope="session")
def http_root(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str]]:
    """A ThreadingHTTPServer on an ephemeral port of 127.0.0.1 over a fresh folder, for the
    whole session (starting one per test costs a poll interval at each shutdown)."""
    root = tmp_path_factory.mktemp("srv")
    handler = functools.partial(_Handler, directory=str(root))
    httpd = _QuietServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05})
    thread.start()
    try:
        yield root, f"http://127.0.0.1:{httpd.server_port}"
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join()


@pytest.fixture
def server(http_root: tuple[Path, str], request: pytest.FixtureRequest) -> Server:
    """The session's server, seen through a folder of this test's own."""
    root, base = http_root
    folder = hashlib.sha256(request.node.nodeid.encode()).hexdigest()[:16]
    (root / folder).mkdir()
    return Server(root / folder, f"{base}/{folder}")


@pytest.fixture(scope="session")
def sources(mocap_dir: Path) -> dict[str, bytes]:
    """Archive path below the top folder -> bytes: the clips of FOLDERS and their manifest."""
    files = {
        f"{folder}/{clip.name}": clip.read_bytes()
        for folder in FOLDERS
        for clip in sorted((mocap_dir / folder).glob("*.bvh"))
    }
    lines = (mocap_dir / "MANIFEST.tsv").read_bytes().splitlines(keepends=True)
    rows = [line for line in lines[1:] if line.split(b"/", 1)[0].decode() in FOLDERS]
    files["MANIFEST.tsv"] = b"".join([lines[0], *rows])
    return files


def _build_zip(
    sources: dict[str, bytes],
    extra: Sequence[tuple[zipfile.ZipInfo, bytes]] = (),
    *,
    top: str | None = TOP,
    compression: int = zipfile.ZIP_DEFLATED,
) -> bytes:
    """A zip of ``sources`` (under ``top/`` with folder entries, like GitHub), a file that
    must be skipped, and ``extra`` members as given."""
    prefix = f"{top}/" if top else ""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression, compresslevel=1) as archive:
        for folder in ("", *(f"{f}/" for f in FOLDERS)):
            if prefix or folder:
                archive.writestr(f"{prefix}{folder}", b"")
        archive.writestr(f"{prefix}LICENSE", b"not part of the database\n")
        for name, data in sources.items():
            archive.writestr(f"{prefix}{name}", data)
        for info, data in extra:
            archive.writestr(info, data)
    return buffer.getvalue()


def _files_below(folder: Path) -> dict[str, bytes]:
    return {
        path.relative_to(folder).as_posix(): path.read_bytes()
        for path in folder.rglob("*")
        if path.is_file()
    }


@pytest.mark.parametrize("top", [TOP, None], ids=["github-layout", "no-top-folder"])
def test_fetch_installs_exactly_the_clips(
    server: Server, sources: dict[str, bytes], tmp_path: Path, top: str | None
) -> None:
    archive = _build_zip(sources, top=top)
    server.publish("cmu.zip", archive)
    url = f"{server.base}{MOVED}cmu.zip"
    digest = hashlib.sha256(archive).hexdigest()
    dest = tmp_path / "data" / "cmu"
    messages: list[str] = []

    report = fetch_cmu(dest, url, sha256=digest.upper(), progress=messages.append)

    clips = [name for name in sources if name.endswith(".bvh")]
    assert report == FetchReport(url, digest, len(archive), len(clips), (), dest)
    assert _files_below(dest) == sources  # exactly these files, byte for byte
    for name in clips:
        assert read_bvh(dest / name).channels.shape[0] > 1
    assert list(dest.parent.iterdir()) == [dest]  # no temporary files left
    assert messages
    assert messages[-1].startswith(f"installed {len(clips)} clips")


def _assert_nothing_left(dest: Path) -> None:
    """Neither dest, nor temporary files, nor the parent folder fetch_cmu created for them."""
    assert not dest.parent.exists()


@pytest.mark.parametrize("parent_exists", [False, True], ids=["new-parent", "shared-parent"])
def test_wrong_sha256_installs_nothing(
    server: Server, sources: dict[str, bytes], tmp_path: Path, parent_exists: bool
) -> None:
    url = server.publish("cmu.zip", _build_zip(sources))
    dest = tmp_path / "data" / "cmu"
    if parent_exists:
        dest.parent.mkdir()
        (dest.parent / "other.txt").write_text("not ours\n")
    with pytest.raises(FetchError, match=r"sha256 of .* expected 0{64}"):
        fetch_cmu(dest, url, sha256="0" * 64)
    if parent_exists:
        assert [p.name for p in dest.parent.iterdir()] == ["other.txt"]
    else:
        _assert_nothing_left(dest)


def test_http_error_names_status_and_url(server: Server, tmp_path: Path) -> None:
    url = f"{server.base}/missing.zip"
    dest = tmp_path / "data" / "cmu"
    with pytest.raises(FetchError, match=f"GET {url} failed: HTTP 404"):
        fetch_cmu(dest, url)
    _assert_nothing_left(dest)


def _member(name: str, *, mode: int = stat.S_IFREG | 0o644) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name)
    info.create_system = 3  # Unix, so external_attr carries the file type
    info.external_attr = mode << 16
    return info


def test_unsafe_members_are_rejected(
    server: Server, sources: dict[str, bytes], tmp_path: Path
) -> None:
    clip = sources["run/09_01.bvh"]  # valid BVH, so only the name can be the reason
    outside = tmp_path / "outside"
    hostile = {
        "../evil.bvh": "'..'",
        f"{TOP}/run/../../../evil.bvh": "'..'",
        "..\\evil.bvh": "'..'",
        f"{outside}/absolute.bvh": "absolute path",
        "C:/evil.bvh": "drive letter",
        f"{TOP}/run/link.bvh": "symbolic link",
        f"{TOP}/run/NULxMARK.bvh": "NUL byte",
    }
    extra = [(_member(name), clip) for name in hostile if "link" not in name]
    extra.append((_member(f"{TOP}/run/link.bvh", mode=stat.S_IFLNK | 0o777), b"../../outside"))
    # zipfile cannot write a NUL into a name; patch both copies of it in the bytes.
    archive = _build_zip(sources, extra).replace(b"NULxMARK", b"NUL\x00MARK")
    url = server.publish("cmu.zip", archive)
    dest = tmp_path / "data" / "cmu"

    report = fetch_cmu(dest, url)

    reasons = {r.member.replace("\\x00", "x"): r.reason for r in report.rejected}
    assert reasons.keys() == hostile.keys()
    for name, expected in hostile.items():
        assert expected in reasons[name], name
    assert _files_below(dest) == sources
    assert not outside.exists()
    written = {p for p in tmp_path.rglob("*.bvh") if not p.is_relative_to(dest)}
    assert written == set()


@pytest.mark.parametrize(
    "compression", [zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED], ids=["stored", "deflated"]
)
def test_corrupt_archive_fails_verification(
    server: Server, sources: dict[str, bytes], tmp_path: Path, compression: int
) -> None:
    archive = bytearray(_build_zip(sources, compression=compression))
    with zipfile.ZipFile(io.BytesIO(archive)) as reader:
        info = reader.getinfo(f"{TOP}/run/09_03.bvh")
    name_length, extra_length = struct.unpack_from("<HH", archive, info.header_offset + 26)
    start = info.header_offset + 30 + name_length + extra_length
    middle = start + info.compress_size // 2
    archive[middle : middle + 8] = bytes(b ^ 0x5A for b in archive[middle : middle + 8])
    url = server.publish("cmu.zip", bytes(archive))
    dest = tmp_path / "data" / "cmu"
    with pytest.raises(FetchError, match=r"corrupt|damaged"):
        fetch_cmu(dest, url)
    _assert_nothing_left(dest)


def test_member_that_is_not_bvh_is_rejected(
    server: Server, sources: dict[str, bytes], tmp_path: Path
) -> None:
    truncated = sources["run/09_02.bvh"][:2000]  # the hierarchy stops mid-way
    bad = {f"{TOP}/run/99_01.bvh": truncated, f"{TOP}/run/99_02.bvh": b"\x89PNG\r\n\x1a\n\x00"}
    url = server.publish("cmu.zip", _build_zip(sources, [(_member(n), d) for n, d in bad.items()]))
    dest = tmp_path / "data" / "cmu"

    report = fetch_cmu(dest, url)

    assert {r.member for r in report.rejected} == bad.keys()
    assert all(r.reason.startswith("not valid BVH") for r in report.rejected)
    assert "NUL" in {r.member: r.reason for r in report.rejected}[f"{TOP}/run/99_02.bvh"]
    assert _files_below(dest) == sources
    assert report.clips == len(sources) - 1


BIG = 1 << 40


@pytest.mark.parametrize(
    ("max_download", "max_total", "max_members", "message"),
    [
        (BIG, 1_000_000, BIG, "unpacks to .* max_total_bytes=1000000"),
        (BIG, BIG, 5, "max_members=5"),
        (1000, BIG, BIG, "larger than max_download_bytes=1000"),
    ],
    ids=["zip-bomb", "too-many-members", "too-large-download"],
)
def test_oversized_archive_is_refused(
    server: Server,
    sources: dict[str, bytes],
    tmp_path: Path,
    max_download: int,
    max_total: int,
    max_members: int,
    message: str,
) -> None:
    url = server.publish("cmu.zip", _build_zip(sources))
    dest = tmp_path / "data" / "cmu"
    with pytest.raises(FetchError, match=message):
        fetch_cmu(
            dest,
            url,
            max_download_bytes=max_download,
            max_total_bytes=max_total,
            max_members=max_members,
        )
    _assert_nothing_left(dest)


def test_existing_dest_needs_overwrite(
    server: Server, sources: dict[str, bytes], tmp_path: Path
) -> None:
    url = server.publish("cmu.zip", _build_zip(sources))
    dest = tmp_path / "data" / "cmu"
    dest.mkdir(parents=True)
    (dest / "old.bvh").write_bytes(b"old")

    with pytest.raises(FetchError, match="already holds files; pass overwrite=True"):
        fetch_cmu(dest, url)
    assert _files_below(dest) == {"old.bvh": b"old"}

    fetch_cmu(dest, url, overwrite=True)
    assert _files_below(dest) == sources
    assert list(dest.parent.iterdir()) == [dest]


def test_cli_fetch_then_list(server: Server, sources: dict[str, bytes], tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from service.cli import app

    data = _build_zip(sources)
    url = server.publish("cmu.zip", data)
    dest = tmp_path / "mocap"
    digest = hashlib.sha256(data).hexdigest()
    runner = CliRunner()
    result = runner.invoke(
        app, ["db", "fetch-cmu", "--url", url, "--sha256", digest, "--dest", str(dest)]
    )
    assert result.exit_code == 0, result.output
    assert f"sha256 {digest}" in result.output
    listed = runner.invoke(app, ["db", "list", "--mocap-dir", str(dest), "--json"])
    assert listed.exit_code == 0, listed.output
    assert sorted(c["id"] for c in json.loads(listed.output)) == sorted(
        Path(name).stem for name in sources if name.endswith(".bvh")
    )
    again = runner.invoke(app, ["db", "fetch-cmu", "--url", url, "--dest", str(dest)])
    assert again.exit_code == 1 and "error:" in again.output
