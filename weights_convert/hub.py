"""Checkpoints named by their Hugging Face repository: ``hf:OWNER/REPO[/FILE][@REVISION]``.

    ref = parse_hub_spec("hf:lch01/StreamVGGT")          # the released checkpoint: checkpoints.pth at main
    fetched = download(ref)                              # a local path in huggingface_hub's own cache

The file comes through ``huggingface_hub.hf_hub_download``: its cache (``HF_HUB_CACHE``, or ``HF_HOME``/hub),
resumed downloads, ``HF_TOKEN`` for private or gated repositories, ``HF_ENDPOINT`` for a mirror and
``HF_HUB_OFFLINE=1`` for the cached copy only; these are read when a download starts, not when the library is
imported. ``Fetched.content_key`` is the hub's ETag of the file (the sha256 of a large file's content), so a
conversion cache keyed by it holds one entry per content, whatever revision or path led to it.

Every failure (no network and no cached copy, a missing repository, revision or file, a cut download) is a
``HubError`` naming the repository and the file and saying how to fetch the file by hand. huggingface_hub resumes
a cut connection with a Range request, writes the download to a temporary ``blobs/<etag>.<id>.incomplete`` and moves
it into place only once its size checks out (and deletes it when the download fails), so a cut download is never
handed on to the converter.
"""

from __future__ import annotations

import contextlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path

from evict3r_jax.pretrained import RELEASED_CHECKPOINT
from weights_convert.convert import ConversionError

logger = logging.getLogger(__name__)

HUB_PREFIX = "hf:"
DEFAULT_FILE = "checkpoints.pth"           # the file name of the released lch01/StreamVGGT checkpoint
DEFAULT_REVISION = "main"
DEFAULT_ENDPOINT = "https://huggingface.co"
RELEASED = RELEASED_CHECKPOINT
TRUE = ("1", "on", "yes", "true")


class HubError(ConversionError):
    """A checkpoint of the hub that cannot be had; the message names the repository, the file and the manual route."""


@dataclass(frozen=True)
class HubFile:
    """One file of a model repository at a revision (a branch, a tag or a commit)."""

    repo_id: str                # OWNER/REPO
    filename: str               # a path inside the repository
    revision: str = DEFAULT_REVISION

    def __str__(self) -> str:
        revision = "" if self.revision == DEFAULT_REVISION else f"@{self.revision}"
        return f"{HUB_PREFIX}{self.repo_id}/{self.filename}{revision}"

    def url(self, endpoint: str) -> str:
        return f"{endpoint}/{self.repo_id}/resolve/{self.revision}/{self.filename}"

    def describe(self) -> str:
        return f"{self.filename} of {self.repo_id} (revision {self.revision})"


@dataclass(frozen=True)
class Fetched:
    """A hub file on this machine."""

    ref: HubFile
    path: Path                  # the snapshot path in the hub cache (a link to its blob)
    content_key: str            # the file's ETag: its sha256 for a large file
    downloaded: bool            # False when the hub cache already held the content
    endpoint: str
    offline: bool

    def record(self) -> dict:
        """For summary.json."""
        return {"repo": self.ref.repo_id, "file": self.ref.filename, "revision": self.ref.revision,
                "endpoint": self.endpoint, "path": str(self.path), "etag": self.content_key,
                "downloaded": self.downloaded, "offline": self.offline}


def is_hub_spec(source) -> bool:
    return isinstance(source, str) and source.startswith(HUB_PREFIX)


def parse_hub_spec(spec: str) -> HubFile:
    """``hf:OWNER/REPO``, ``hf:OWNER/REPO/FILE`` (FILE may hold folders), with ``@REVISION`` after REPO or FILE."""
    text = spec[len(HUB_PREFIX):] if is_hub_spec(spec) else spec
    parts = text.split("/", 2)
    if len(parts) < 2 or not parts[0] or not parts[1]:
        raise HubError(f"option --checkpoint {spec}: write hf:OWNER/REPO, hf:OWNER/REPO/FILE or either with "
                       f"@REVISION (e.g. {RELEASED})")
    owner, repo, filename = parts[0], parts[1], parts[2] if len(parts) == 3 else ""
    revision = DEFAULT_REVISION
    if "@" in repo:
        repo, revision = repo.split("@", 1)
    elif "@" in filename:
        filename, revision = filename.rsplit("@", 1)
    filename = filename.strip("/") or DEFAULT_FILE
    if not repo or not revision or "@" in revision:
        raise HubError(f"option --checkpoint {spec}: one @REVISION after the repository or the file "
                       f"(e.g. {RELEASED}@main)")
    return HubFile(f"{owner}/{repo}", filename, revision)


def endpoint() -> str:
    return os.environ.get("HF_ENDPOINT", DEFAULT_ENDPOINT).rstrip("/")


def offline() -> bool:
    return os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in TRUE


def hub_cache_dir() -> Path:
    """huggingface_hub's cache folder as the environment names it now."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"]).expanduser()
    home = os.environ.get("HF_HOME") or os.path.join(os.environ.get("XDG_CACHE_HOME", "~/.cache"), "huggingface")
    return Path(home).expanduser() / "hub"


def manual_route(ref: HubFile) -> str:
    return (f"to fetch it by hand: `hf download {ref.repo_id} {ref.filename}"
            f"{'' if ref.revision == DEFAULT_REVISION else f' --revision {ref.revision}'}` or {ref.url(endpoint())}, "
            f"then --checkpoint PATH/{Path(ref.filename).name}")


def _fail(ref: HubFile, why: str) -> HubError:
    return HubError(f"checkpoint {ref}: {why}; {manual_route(ref)}")


def _hub_error(ref: HubFile, error: Exception) -> HubError:
    """The message for an HTTP answer of the hub (missing repository, revision, file; no access)."""
    from huggingface_hub import errors

    if isinstance(error, errors.GatedRepoError):
        return _fail(ref, f"repository {ref.repo_id} is gated: accept its terms on the hub and set HF_TOKEN")
    if isinstance(error, errors.RepositoryNotFoundError):
        return _fail(ref, f"no repository {ref.repo_id} on {endpoint()} (or it is private: set HF_TOKEN)")
    if isinstance(error, errors.RevisionNotFoundError):
        return _fail(ref, f"repository {ref.repo_id} has no revision {ref.revision}")
    if isinstance(error, errors.EntryNotFoundError):
        return _fail(ref, f"repository {ref.repo_id} has no file {ref.filename} at revision {ref.revision}")
    status = getattr(getattr(error, "response", None), "status_code", None)
    return _fail(ref, f"the hub answered {status or type(error).__name__} for {ref.describe()}: "
                      f"{str(error).splitlines()[0] if str(error) else ''}")


def _blobs(ref: HubFile, cache: Path) -> Path:
    return cache / f"models--{ref.repo_id.replace('/', '--')}" / "blobs"


def _cached(ref: HubFile, cache: Path, why: str) -> Path:
    """The hub cache's copy of ``ref`` (no request is made); HubError saying ``why`` it is needed."""
    from huggingface_hub import hf_hub_download

    try:
        return Path(hf_hub_download(ref.repo_id, ref.filename, revision=ref.revision, cache_dir=cache,
                                    local_files_only=True))
    except Exception:  # noqa: BLE001 - LocalEntryNotFoundError, or a cache entry in a bad state
        raise _fail(ref, f"{why}, and the hub cache {cache} holds no copy of {ref.describe()}") from None


def download(ref: HubFile, progress: bool = True) -> Fetched:
    """``ref`` in the hub cache, downloaded (with a progress bar) unless it is there already; HubError otherwise.

    One HEAD request without retries comes first: it says at once whether the hub can be reached, and its ETag
    whether the cache already holds the content. Unreachable (or ``HF_HUB_OFFLINE=1``): the cached copy, as
    huggingface_hub does offline."""
    from huggingface_hub import errors, get_hf_file_metadata, hf_hub_download
    from huggingface_hub.utils import disable_progress_bars

    cache, where = hub_cache_dir(), endpoint()
    if offline():
        path = _cached(ref, cache, "HF_HUB_OFFLINE is set")
        logger.info("%s: the hub cache's copy %s (HF_HUB_OFFLINE is set: nothing downloaded)", ref, path)
        return Fetched(ref, path, path.resolve().name, False, where, True)
    try:
        etag = get_hf_file_metadata(ref.url(where)).etag
    except (errors.HfHubHTTPError, errors.EntryNotFoundError) as error:
        raise _hub_error(ref, error) from None
    except Exception as error:  # noqa: BLE001 - no network: connection refused, DNS, timeouts, proxies
        path = _cached(ref, cache, f"cannot reach {where} ({type(error).__name__}: {error})")
        logger.warning("%s: cannot reach %s; using the hub cache's copy %s", ref, where, path)
        return Fetched(ref, path, path.resolve().name, False, where, True)
    had = etag is not None and (_blobs(ref, cache) / etag).is_file()
    if not had:
        logger.info("downloading %s from %s into the hub cache %s", ref.describe(), where, cache)
    quiet = contextlib.nullcontext() if progress else disable_progress_bars()
    try:
        with quiet:
            path = Path(hf_hub_download(ref.repo_id, ref.filename, revision=ref.revision, cache_dir=cache,
                                        endpoint=where))
    except (errors.RepositoryNotFoundError, errors.RevisionNotFoundError, errors.EntryNotFoundError) as error:
        raise _hub_error(ref, error) from None
    except Exception as error:  # noqa: BLE001 - a cut connection, a failing server, a size that does not check out
        raise _fail(ref, f"the download of {ref.describe()} from {where} failed ({type(error).__name__}: "
                         f"{str(error).splitlines()[0] if str(error) else ''}); nothing was kept: run again") from None
    if had:
        logger.info("%s: the hub cache's copy %s (nothing downloaded)", ref, path)
    else:
        logger.info("downloaded %s (%.1f MB)", path, path.stat().st_size / 1e6)
    return Fetched(ref, path, path.resolve().name, not had, where, False)
