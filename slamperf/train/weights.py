"""Pretrained ImageNet weights: where they live, how to fetch them, how to load them offline.

Compute nodes of a cluster usually have no internet, so training never downloads: it reads
a local state-dict file (``train.model.weights``) or the file torchvision's weights API
would have put in the torch hub cache (``$TORCH_HOME/hub/checkpoints/<file>``, default
``~/.cache/torch``). ``slamperf weights fetch`` fills that cache on a login node (or from a
mirror, ``--url``), checked and resumable; a shared ``TORCH_HOME`` makes it visible to the
compute nodes.
"""

from __future__ import annotations

import hashlib
import http.client
import logging
import os
import re
import urllib.error
import urllib.request
from pathlib import Path

import torch
import torchvision

from slamperf.errors import TrainingError
from slamperf.train.config import Arch
from slamperf.train.model import BACKBONES

log = logging.getLogger(__name__)

#: torch hub's convention: ``<name>-<first hex digits of the file's SHA-256>.<ext>``
HASH_IN_NAME = re.compile(r"-([a-f0-9]{8,64})\.")
CHUNK = 1 << 16


def _default_weights(arch: Arch) -> torchvision.models.WeightsEnum:
    return BACKBONES[arch].weights_enum.DEFAULT


def cache_path(arch: Arch) -> Path:
    """Where torchvision's download of ``arch``'s default ImageNet weights is (or would be)."""
    url = _default_weights(arch).url
    return Path(torch.hub.get_dir()) / "checkpoints" / Path(url).name


def partial_path(arch: Arch) -> Path:
    """Where :func:`fetch` keeps an unfinished download: ``hub/partial/``, outside the cache
    training reads, so a partial or unchecked file is never loaded as weights."""
    return cache_path(arch).parent.parent / "partial" / cache_path(arch).name


def expected_sha256(name: str) -> str:
    """The SHA-256 prefix a torch hub file name carries (``alexnet-owt-7be5be79.pth``)."""
    found = HASH_IN_NAME.search(name)
    if not found:
        raise TrainingError(f"{name}: no SHA-256 prefix in the file name; give --sha256")
    return found.group(1)


def _download(url: str, partial: Path, timeout_s: float) -> None:
    """Fetch ``url`` into ``partial``, resuming what is there (HTTP Range).

    A server that ignores the range (200, not 206) sends the whole file: the partial is
    restarted, not appended to. Fewer bytes than the response's Content-Length (a dropped
    connection) is refused, the bytes kept for the next fetch to resume.
    """
    have = partial.stat().st_size if partial.is_file() else 0
    headers = {"Range": f"bytes={have}-"} if have else {}
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers),
                                    timeout=timeout_s) as response:  # fmt: skip
            resumed = bool(have) and response.status == 206
            expected = response.length
            got = 0
            with partial.open("ab" if resumed else "wb") as fh:
                while chunk := response.read(CHUNK):
                    fh.write(chunk)
                    got += len(chunk)
    except urllib.error.HTTPError as err:
        if err.code == 416 and have:  # the partial already holds the whole file
            return
        raise TrainingError(f"{url}: HTTP {err.code} {err.reason}") from err
    except (OSError, http.client.HTTPException) as err:
        raise TrainingError(
            f"{url}: download failed ({err}); nothing was put in the cache; run "
            "`slamperf weights fetch` again to resume"
        ) from err
    if expected is not None and got < expected:
        total = partial.stat().st_size
        raise TrainingError(
            f"{url}: download truncated ({got} of {expected} bytes, {total} kept in {partial}); "
            "nothing was put in the cache; run `slamperf weights fetch` again to resume"
        )


def fetch(
    arch: Arch, url: str | None = None, sha256: str | None = None, timeout_s: float = 60.0
) -> Path:
    """Download ``arch``'s default ImageNet weights into the hub cache (needs internet).

    Run on a login node: compute nodes usually have no internet, and training never
    downloads. ``url`` is a mirror of torchvision's file (default: torchvision's URL); the
    file is saved under torchvision's name, where training looks. It is checked against
    ``sha256`` (full hex digest) when given, else against the SHA-256 prefix in torchvision's
    file name, and moved into the cache only when complete and right: a wrong checksum
    deletes the download, a truncated one stays in :func:`partial_path` to be resumed.
    """
    weights = _default_weights(arch)
    target = cache_path(arch)
    url = url or weights.url
    if sha256 is not None and not re.fullmatch(r"[0-9a-fA-F]{64}", sha256):
        raise TrainingError(f"--sha256 {sha256!r}: expected 64 hex digits")
    want = (sha256 or expected_sha256(target.name)).lower()
    partial = partial_path(arch)
    partial.parent.mkdir(parents=True, exist_ok=True)
    _download(url, partial, timeout_s)
    digest = hashlib.sha256()
    with partial.open("rb") as fh:
        while chunk := fh.read(1 << 20):
            digest.update(chunk)
    got = digest.hexdigest()
    if not got.startswith(want):
        partial.unlink()
        raise TrainingError(
            f"{url}: SHA-256 {got[:16]}… does not match the expected {want}; the download was "
            "deleted and nothing was put in the cache"
        )
    target.parent.mkdir(parents=True, exist_ok=True)
    os.replace(partial, target)
    log.info("weights for %s at %s", arch, target)
    return target


def load_state(arch: Arch, path: Path | None) -> dict[str, torch.Tensor]:
    """Load a state dict from ``path`` or, when None, from the hub cache; never downloads.

    Raises TrainingError saying how to get the weights when the file is missing.
    """
    source = path if path is not None else cache_path(arch)
    if not source.is_file():
        where = "train.model.weights" if path is not None else "the torch hub cache"
        raise TrainingError(
            f"pretrained weights for {arch} not found at {source} ({where}); run "
            f"`slamperf weights fetch --arch {arch}` on a machine with internet (it honours "
            "TORCH_HOME; copy the file over if the compute node's cache differs), or set "
            "train.model.weights to a local state-dict file, or set train.model.pretrained: false"
        )
    try:
        state = torch.load(source, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for unreadable files
        raise TrainingError(f"{source}: not a readable torch state dict: {err}") from err
    if not isinstance(state, dict):
        raise TrainingError(f"{source}: expected a state dict, got {type(state).__name__}")
    return state
