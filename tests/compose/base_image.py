"""The images of the compose test, built without a registry.

No image registry is reachable from this machine, so the test builds its own base: Debian
bookworm from debootstrap (the host's own Debian mirror), Python 3.11 in a venv at /usr/local
laid out as the official `python:3.11-slim` image lays it out (`python`, `pip` on PATH), and
`redis-server`, so the same image stands in for `python:3.11-slim` (the Dockerfile's BASE_IMAGE)
and for `redis:7-alpine` (ALVA_REDIS_IMAGE).

The debootstrap tree is cached as a tarball under ~/.cache/alva-compose, keyed on a hash of the
recipe below, so only the first run pays for it. The host's apt sources, apt configuration, local
CA certificates and pip configuration are added at test time (`host_config_layer`), in a layer of
their own built from a temporary folder: they are never committed, and never cached.

Run alone to warm the cache: `python tests/compose/base_image.py`.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SUITE = "bookworm"
PACKAGES = ["python3", "python3-venv", "redis-server", "libglib2.0-0", "ca-certificates", "curl"]
# Run in the chroot after debootstrap: the venv at /usr/local (what the official image's
# /usr/local/bin/python is), and no apt caches in the image.
SETUP = """set -e
python3 -m venv /usr/local
/usr/local/bin/python -m pip --version
apt-get clean
rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin
"""
RECIPE = {"suite": SUITE, "variant": "minbase", "packages": PACKAGES, "setup": SETUP, "version": 1}
CACHE = Path(os.environ.get("ALVA_COMPOSE_CACHE", Path.home() / ".cache" / "alva-compose"))


def recipe_key() -> str:
    return hashlib.sha256(json.dumps(RECIPE, sort_keys=True).encode()).hexdigest()[:16]


def host_debian_mirror() -> str:
    """The host's Debian mirror, read from its apt sources (deb822 `.sources` or one-line `.list`)."""
    files = [Path("/etc/apt/sources.list"), *sorted(Path("/etc/apt/sources.list.d").glob("*"))]
    for path in files:
        if not path.is_file() or path.suffix not in (".list", ".sources", ""):
            continue
        text = path.read_text()
        for uri in re.findall(r"^URIs:\s*(\S+)", text, re.MULTILINE) + re.findall(
            r"^deb\s+(?:\[[^]]*\]\s+)?(\S+)", text, re.MULTILINE
        ):
            if uri.rstrip("/").endswith("/debian"):
                return uri
    return "http://deb.debian.org/debian"


def base_tarball(log=sys.stderr) -> Path:
    """The debootstrap tree as a tar, built once per recipe (minutes), then taken from the cache."""
    tarball = CACHE / f"bookworm-python311-{recipe_key()}.tar"
    if tarball.exists():
        return tarball
    CACHE.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="alva-debootstrap-", dir=CACHE) as tmp:
        root = Path(tmp) / "root"
        started = time.monotonic()
        subprocess.run(
            [
                "debootstrap",
                "--variant=minbase",
                f"--include={','.join(PACKAGES)}",
                SUITE,
                str(root),
                host_debian_mirror(),
            ],
            check=True,
            stdout=log,
            stderr=log,
            timeout=1800,
        )
        subprocess.run(
            ["chroot", str(root), "sh", "-c", SETUP],
            check=True,
            stdout=log,
            stderr=log,
            timeout=600,
            env={"PATH": "/usr/sbin:/usr/bin:/sbin:/bin", "LANG": "C.UTF-8"},
        )
        partial = tarball.with_suffix(".partial")
        subprocess.run(["tar", "--numeric-owner", "-C", str(root), "-cf", str(partial), "."], check=True, timeout=600)
        partial.rename(tarball)
        print(f"base tarball built in {time.monotonic() - started:.0f} s: {tarball}", file=log)
    return tarball


def import_rootfs(docker: list[str], env: dict) -> str:
    """`docker import` of the cached tarball, as the official image sets PATH and LANG."""
    tag = f"alva-compose-rootfs:{recipe_key()}"
    subprocess.run(
        [
            *docker,
            "import",
            "--change",
            "ENV PATH=/usr/local/bin:/usr/local/sbin:/usr/sbin:/usr/bin:/sbin:/bin",
            "--change",
            "ENV LANG=C.UTF-8",
            str(base_tarball()),
            tag,
        ],
        env=env,
        check=True,
        capture_output=True,
        timeout=600,
    )
    return tag


# --- the host's configuration, added at test time --------------------------------------------


def _copy(src: Path, tree: Path) -> None:
    dest = tree / src.relative_to("/")
    dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(src, dest)


def host_apt_and_ca_files() -> list[Path]:
    """What apt and TLS need to work in a build as they do here: the enabled apt sources, the
    keyrings they name, apt configuration that sets Acquire:: options (proxies, auth, checks),
    apt auth files, and the local CA certificates."""
    apt = Path("/etc/apt")
    sources = [
        p
        for p in [apt / "sources.list", *sorted((apt / "sources.list.d").glob("*"))]
        if p.is_file() and p.suffix in (".list", ".sources")
    ]
    keyrings = {
        Path(k)
        for s in sources
        for k in re.findall(r"(?:Signed-By:\s*|signed-by=)(/\S+?)(?:\]|\s|$)", s.read_text(), re.MULTILINE)
    }
    conf = [
        p
        for p in sorted((apt / "apt.conf.d").glob("*"))
        if p.is_file() and "Acquire::" in p.read_text(errors="replace")
    ]
    auth = [p for p in sorted((apt / "auth.conf.d").glob("*")) if p.is_file()]
    cas = sorted(Path("/usr/local/share/ca-certificates").glob("**/*.crt"))
    return [*sources, *sorted(k for k in keyrings if k.is_file()), *conf, *auth, *cas]


def host_pip_config() -> dict[str, str]:
    """The host's effective pip configuration (files and PIP_* variables), as `pip config list`
    reports it: key -> value, the environment winning over files as in pip."""
    out = subprocess.run(
        [sys.executable, "-m", "pip", "config", "list"], capture_output=True, text=True, timeout=60
    ).stdout
    found: dict[str, str] = {}
    for line in out.splitlines():
        scope_key, _, value = line.partition("=")
        scope, _, key = scope_key.rpartition(".")
        value = value.strip().strip("'\"")
        if key and (scope == ":env:" or key not in found):
            found[key] = value
    return found


LOCAL_LOCATIONS = ("find-links", "extra-index-url", "index-url")
FILE_OPTIONS = ("constraint", "requirement")


def container_pip_config(host: dict[str, str], served: str, tree: Path, serve_root: Path) -> str:
    """The host's pip configuration for the builds: local indexes and wheel folders become URLs
    of the loopback index server (their folders are linked under `serve_root`), constraint files
    are copied in, and the certificate bundle is the base's own (which has the host's CAs)."""
    lines = ["[global]"]
    for key, value in host.items():
        if key in LOCAL_LOCATIONS:
            urls = []
            for item in value.split():
                path = item.removeprefix("file://")
                if path.startswith("/"):
                    # An index's pages link to files beside `simple/` (../../files/x.whl): serve its parent.
                    folder = Path(path).parent if Path(path).name == "simple" else Path(path)
                    link = serve_root / str(folder).lstrip("/")
                    if not link.exists():
                        link.parent.mkdir(parents=True, exist_ok=True)
                        link.symlink_to(folder)
                    item = served + path
                urls.append(item)
            value = " ".join(urls)
        elif key in FILE_OPTIONS:
            _copy(Path(value), tree)
        elif key == "cert":
            value = "/etc/ssl/certs/ca-certificates.crt"
        lines.append(f"{key} = {value}")
    return "\n".join(lines) + "\n"


def base_context(workdir: Path, served: str, serve_root: Path) -> str:
    """Writes the build context of the test's base image into `workdir`: the cached rootfs plus,
    in a layer of its own, the host's apt, CA and pip configuration (never committed, never
    cached). Returns a digest of everything that makes the image."""
    tree = workdir / "tree"
    for path in host_apt_and_ca_files():
        _copy(path, tree)
    (tree / "etc").mkdir(parents=True, exist_ok=True)
    (tree / "etc" / "pip.conf").write_text(container_pip_config(host_pip_config(), served, tree, serve_root))
    # The host's sources replace debootstrap's (else apt reads each twice).
    (workdir / "Dockerfile").write_text(
        f"FROM alva-compose-rootfs:{recipe_key()}\n"
        "RUN rm -f /etc/apt/sources.list /etc/apt/sources.list.d/*\n"
        "COPY tree/ /\nRUN update-ca-certificates\n"
    )
    digest = hashlib.sha256(recipe_key().encode())
    for path in sorted(p for p in workdir.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(workdir)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()[:16]


BASE_TAG = "alva-compose-base:test"


def build_base(docker: list[str], env: dict, workdir: Path) -> str:
    """The base image of the test, from the context `base_context` wrote."""
    import_rootfs(docker, env)
    subprocess.run(
        [*docker, "build", "--network", "host", "-t", BASE_TAG, str(workdir)],
        env=env,
        check=True,
        capture_output=True,
        timeout=600,
    )
    return BASE_TAG


# --- the loopback package index of the builds ------------------------------------------------


class PackageIndex:
    """A directory index on 127.0.0.1 (python's http.server) that the builds reach through host
    networking: the host's local pip indexes and wheel folders (linked in by
    `container_pip_config`), and a PEP 503 index holding torch's CPU wheel alone
    (`torch_index_url`, the Dockerfile's TORCH_INDEX_URL)."""

    def __init__(self, root: Path, port: int = 0):
        import functools
        import threading
        from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

        class Quiet(SimpleHTTPRequestHandler):
            def log_message(self, *args):  # the builds' logs show what pip fetched
                pass

        self.root = root
        root.mkdir(parents=True, exist_ok=True)
        handler = functools.partial(Quiet, directory=str(root))
        try:  # the port of the last run, so that the base image (its pip.conf names it) is the same
            self.server = ThreadingHTTPServer(("127.0.0.1", port), handler)
        except OSError:
            self.server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def add_torch(self, version: str = "2.13.0") -> str:
        """torch's wheel, found as the host's pip finds it (a local wheel folder or index here,
        the registry elsewhere) and cached; returns the index URL to give as TORCH_INDEX_URL."""
        wheels = CACHE / "wheels"
        found = sorted(wheels.glob(f"torch-{version}*.whl"))
        if not found:
            wheels.mkdir(parents=True, exist_ok=True)
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "pip",
                    "download",
                    f"torch=={version}",
                    "--no-deps",
                    "--only-binary=:all:",
                    "--python-version",
                    "3.11",
                    "-d",
                    str(wheels),
                ],
                check=True,
                capture_output=True,
                timeout=1800,
            )
            found = sorted(wheels.glob(f"torch-{version}*.whl"))
        project = self.root / "torch-index" / "simple" / "torch"
        project.mkdir(parents=True, exist_ok=True)
        links = []
        for wheel in found:
            (project / wheel.name).unlink(missing_ok=True)
            (project / wheel.name).symlink_to(wheel)
            links.append(f'<a href="{wheel.name.replace("+", "%2B")}">{wheel.name}</a>')
        (project / "index.html").write_text("<!DOCTYPE html><html><body>\n" + "\n".join(links) + "\n</body></html>\n")
        return f"{self.url}/torch-index/simple"

    def stop(self) -> None:
        self.server.shutdown()
        self.server.server_close()


if __name__ == "__main__":
    print(base_tarball())
