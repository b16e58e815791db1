"""``slamperf weights fetch`` for real: an HTTP server on 127.0.0.1 serves a weights file.

Checked: the checksum (a wrong one deletes the download, nothing enters the cache); a
truncated download refused in one line and resumed by the next fetch (HTTP Range), or
restarted when the server ignores ranges; then training with ``pretrained: true`` loads the
fetched file from the hub cache.
"""

from __future__ import annotations

import hashlib
import io
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import torch
import torchvision
from train_tables import make_table, tiny_config

from slamperf.cli import main
from slamperf.train import weights
from slamperf.train.config import Arch
from slamperf.train.train import train


class Served:
    """What the server sends: ``data``; ``cut`` bytes then a dropped connection (None: all);
    ``ranges``: whether it honours Range. ``seen`` records each request's Range header."""

    def __init__(self, data: bytes) -> None:
        self.data, self.cut, self.ranges, self.seen = data, None, True, []


def _handler(served: Served) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            header = self.headers.get("Range")
            served.seen.append(header)
            start = int(header.removeprefix("bytes=").rstrip("-")) if header else 0
            if header and served.ranges:
                if start >= len(served.data):
                    self.send_response(416)
                    self.end_headers()
                    return
                self.send_response(206)
                self.send_header("Content-Range", f"bytes {start}-{len(served.data) - 1}/*")
            else:
                start = 0
                self.send_response(200)
            body = served.data[start:]
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body if served.cut is None else body[: served.cut])
            self.wfile.flush()
            self.close_connection = True

        def log_message(self, *args: object) -> None:
            pass

    return Handler


@pytest.fixture(scope="module")
def state() -> tuple[dict[str, torch.Tensor], bytes]:
    """A resnet18 state dict with known random values (float16: half the bytes to serve)."""
    torch.manual_seed(21)
    tensors = {
        k: v.half() for k, v in torchvision.models.resnet18(weights=None).state_dict().items()
    }
    buffer = io.BytesIO()
    torch.save(tensors, buffer)
    return tensors, buffer.getvalue()


@pytest.fixture
def server(state) -> Iterator[tuple[Served, str]]:
    served = Served(state[1])
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), _handler(served))
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield served, f"http://127.0.0.1:{httpd.server_address[1]}/resnet18-mirror.pth"
    httpd.shutdown()
    httpd.server_close()


@pytest.fixture
def torch_home(tmp_path, monkeypatch) -> Path:
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    return tmp_path / "torch" / "hub" / "checkpoints"


def _fetch(url: str, digest: str) -> list[str]:
    return ["weights", "fetch", "--arch", "resnet18", "--url", url, "--sha256", digest]


def _cache(torch_home: Path) -> list[str]:
    return sorted(p.name for p in torch_home.iterdir()) if torch_home.exists() else []


def test_fetch_verifies_the_checksum_and_training_loads_it(
    server, state, torch_home, tmp_path, capsys
) -> None:
    served, url = server
    digest = hashlib.sha256(served.data).hexdigest()
    assert main(_fetch(url, digest)) == 0
    target = weights.cache_path(Arch.RESNET18)
    assert capsys.readouterr().out.strip() == str(target)
    assert _cache(torch_home) == [target.name] and target.name.startswith("resnet18-")
    assert hashlib.sha256(target.read_bytes()).hexdigest() == digest
    assert main(["weights", "path", "--arch", "resnet18"]) == 0
    # training with pretrained weights reads them from the hub cache (frozen backbone: unchanged)
    table = make_table(tmp_path / "data")
    model = {"arch": "resnet18", "pretrained": True, "input_size": [64, 192]}
    train(tiny_config(table, model=model, epochs=1), tmp_path / "run")
    trained = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)["model"]
    for key in ("layer4.1.conv2.weight", "layer1.0.conv1.weight"):
        torch.testing.assert_close(trained[f"backbone.{key}"], state[0][key].float())


def test_a_wrong_checksum_leaves_nothing(server, torch_home, capsys) -> None:
    served, url = server
    assert main(_fetch(url, "0" * 64)) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "does not match the expected 0000" in err and "deleted" in err
    assert _cache(torch_home) == []
    assert not weights.partial_path(Arch.RESNET18).exists()
    # torchvision's own name carries a hash prefix this file does not have
    assert main(["weights", "fetch", "--arch", "resnet18", "--url", url]) == 2
    assert (
        f"does not match the expected {weights.expected_sha256(weights.cache_path(Arch.RESNET18).name)}"
        in capsys.readouterr().err
    )
    assert _cache(torch_home) == []


def test_a_truncated_download_is_refused_then_resumed(server, torch_home, capsys) -> None:
    served, url = server
    digest = hashlib.sha256(served.data).hexdigest()
    served.cut = 1_000_000
    assert main(_fetch(url, digest)) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"truncated (1000000 of {len(served.data)} bytes" in err
    assert _cache(torch_home) == []  # nothing training could load
    assert weights.partial_path(Arch.RESNET18).stat().st_size == 1_000_000
    served.cut = None
    assert main(_fetch(url, digest)) == 0
    assert served.seen == [None, "bytes=1000000-"]  # the second fetch asked for the rest
    target = weights.cache_path(Arch.RESNET18)
    assert hashlib.sha256(target.read_bytes()).hexdigest() == digest
    assert not weights.partial_path(Arch.RESNET18).exists()


def test_a_server_without_ranges_restarts_cleanly(server, torch_home) -> None:
    served, url = server
    digest = hashlib.sha256(served.data).hexdigest()
    served.cut, served.ranges = 300_000, False
    assert main(_fetch(url, digest)) == 2
    served.cut = None
    assert main(_fetch(url, digest)) == 0  # 200 to the range request: written from byte 0
    assert served.seen == [None, "bytes=300000-"]
    target = weights.cache_path(Arch.RESNET18)
    assert hashlib.sha256(target.read_bytes()).hexdigest() == digest


def test_an_unreachable_server_and_a_bad_digest_are_one_line(torch_home, capsys) -> None:
    assert main(_fetch("http://127.0.0.1:9/none.pth", "a" * 64)) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "download failed" in err
    assert main(_fetch("http://127.0.0.1:9/none.pth", "abc")) == 2
    assert "--sha256 'abc': expected 64 hex digits" in capsys.readouterr().err
    assert _cache(torch_home) == []
