"""Check a `chunkrl report` page and render it to a PNG in headless Chromium.

    .venv/bin/python -m chunkrl.cli report runs/demo/ppo
    .venv/bin/python benchmarks/report_screenshot.py runs/demo/ppo/report.html --out docs/report.png

(a) Every <img>, <video> and <source> src must be a `data:` URI whose base64 payload decodes
    and starts with its type's magic bytes (PNG, MP4, ...) or a relative file that exists
    (checked the same way); a remote src or <link href> fails, since the page must open
    offline. Any failure: one line per element on stderr, exit status 1.
(b) Unless --check-only: Chromium loads the page once with a small script that lists images
    the browser could not decode (`naturalWidth == 0`; also a failure) and measures the page
    height, then screenshots it at that height (at most --max-height), palette-compressed
    when it is over --max-kb.
"""

from __future__ import annotations

import argparse
import base64
import binascii
import json
import re
import shutil
import subprocess
import sys
import tempfile
from html.parser import HTMLParser
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",  # root in a container
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
    "--mute-audio",
]
# what a payload of each type starts with: (offset, bytes)
MAGIC = {
    "image/png": [(0, b"\x89PNG\r\n\x1a\n")],
    "image/jpeg": [(0, b"\xff\xd8\xff")],
    "image/gif": [(0, b"GIF87a"), (0, b"GIF89a")],
    "image/webp": [(8, b"WEBP")],
    "video/mp4": [(4, b"ftyp")],
    "video/webm": [(0, b"\x1a\x45\xdf\xa3")],
}
SUFFIX_MIME = {
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
    ".gif": "image/gif",
    ".webp": "image/webp",
    ".mp4": "video/mp4",
    ".webm": "video/webm",
}
MEDIA_TAGS = ("img", "video", "source")
DATA_URI = re.compile(r"data:([\w.+-]+/[\w.+-]+)((?:;[\w.+-]+=[^;,]*)*);base64,(.*)", re.S)


class MediaRefs(HTMLParser):
    """Collects (tag, attribute, value, line) of every media src and every <link href>."""

    def __init__(self) -> None:
        super().__init__()
        self.refs: list[tuple[str, str, str | None, int]] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        line = self.getpos()[0]
        if tag in MEDIA_TAGS and ("src" in a or tag != "video"):  # <video> may hold <source>s
            self.refs.append((tag, "src", a.get("src"), line))
        elif tag == "link" and "href" in a:
            self.refs.append((tag, "href", a["href"], line))
        elif tag == "script" and "src" in a:
            self.refs.append((tag, "src", a["src"], line))


def _magic_ok(data: bytes, mime: str) -> bool:
    return any(data[off : off + len(m)] == m for off, m in MAGIC[mime])


def check_data_uri(value: str) -> str | None:
    """None if `value` is a well-formed base64 data URI of a known media type; else why not."""
    m = DATA_URI.fullmatch(value.strip())
    if not m:
        return "not a base64 data: URI"
    mime, payload = m.group(1).lower(), re.sub(r"\s+", "", m.group(3))
    if mime not in MAGIC:
        return f"data URI of unsupported type {mime}"
    try:
        data = base64.b64decode(payload, validate=True)
    except (binascii.Error, ValueError) as e:
        return f"{mime} payload is not valid base64 ({e})"
    if not _magic_ok(data, mime):
        return f"{mime} payload does not start with {mime}'s magic bytes"
    return None


def check_reference(value: str | None, base: Path) -> str | None:
    """None if `value` (a src/href) loads offline; else the reason it would not."""
    if not value:
        return "empty or missing src"
    if value.startswith("data:"):
        return check_data_uri(value)
    if re.match(r"^[a-zA-Z][\w+.-]*:|^//", value):  # http:, https:, file:, //cdn...
        return f"external reference {value[:80]!r}"
    path = base / value.split("#")[0].split("?")[0]
    if not path.is_file():
        return f"file {path} does not exist"
    mime = SUFFIX_MIME.get(path.suffix.lower())
    if mime and not _magic_ok(path.read_bytes()[:16], mime):
        return f"file {path} is not a {mime}"
    return None


def check_page(html_path: Path) -> list[str]:
    """One line per element whose reference does not load offline (empty: the page is fine)."""
    parser = MediaRefs()
    parser.feed(html_path.read_text(encoding="utf-8"))
    problems = []
    for tag, attr, value, line in parser.refs:
        why = check_reference(value, html_path.parent)
        if why:
            problems.append(f"{html_path}:{line}: <{tag} {attr}=...> {why}")
    return problems


# ---------------------------------------------------------------- rendering

PROBE = """<script>
window.addEventListener('load', () => {
  const bad = [...document.images].filter(i => !i.complete || i.naturalWidth === 0)
    .map(i => i.alt || i.src.slice(0, 60));
  document.documentElement.setAttribute('data-probe', JSON.stringify(
    {broken: bad, images: document.images.length,
     height: Math.ceil(document.documentElement.scrollHeight)}));
});
</script>"""


def _chromium(args: list[str], timeout: float) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory(prefix="chromium-profile-") as profile:
        return subprocess.run(
            [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
            capture_output=True,
            text=True,
            timeout=timeout,
        )


def probe_page(html_path: Path, width: int, timeout: float) -> dict | None:
    """Load a copy of the page with `PROBE` added: {"broken": [...], "images", "height"}, or
    None when the browser gave no answer (then only the static check counts)."""
    page = html_path.read_text(encoding="utf-8").replace("</body>", PROBE + "</body>", 1)
    # a <base> keeps relative references resolving against the original's folder
    base = f'<base href="{html_path.resolve().parent.as_uri()}/">'
    page = re.sub(r"<head[^>]*>", lambda m: m.group(0) + base, page, count=1)
    with tempfile.TemporaryDirectory(prefix="report-probe-") as tmp:
        copy = Path(tmp) / html_path.name
        copy.write_text(page, encoding="utf-8")
        r = _chromium(
            ["--dump-dom", "--virtual-time-budget=10000", f"--window-size={width},1000"]
            + [copy.as_uri()],
            timeout,
        )
    m = re.search(r"data-probe=\"([^\"]*)\"", r.stdout)
    if not m:
        return None
    return json.loads(m.group(1).replace("&quot;", '"').replace("&amp;", "&"))


def screenshot(html_path: Path, out: Path, width: int, height: int, timeout: float) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    r = _chromium(
        [
            f"--screenshot={out.resolve()}",
            f"--window-size={width},{height}",
            "--virtual-time-budget=10000",
            html_path.resolve().as_uri(),
        ],
        timeout,
    )
    if not out.exists():
        sys.exit(f"error: chromium wrote no screenshot of {html_path}: {r.stderr.strip()[-300:]}")


def shrink_png(path: Path, max_kb: int) -> None:
    """Palette-compress the screenshot when it is over `max_kb` (a report is mostly flat
    colours: 256 colours lose nothing visible)."""
    if path.stat().st_size <= max_kb * 1024:
        return
    from PIL import Image

    with Image.open(path) as im:
        small = im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    small.save(path, optimize=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("html", type=Path, help="a page written by `chunkrl report`")
    ap.add_argument("--out", type=Path, help="screenshot PNG (default: the page's name .png)")
    ap.add_argument("--check-only", action="store_true", help="(a) only: no browser")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--max-height", type=int, default=2400)
    ap.add_argument("--max-kb", type=int, default=400)
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds per browser run")
    args = ap.parse_args()
    if not args.html.is_file():
        sys.exit(f"error: {args.html} does not exist")
    problems = check_page(args.html)
    if problems:
        print("\n".join(problems), file=sys.stderr)
        sys.exit(1)
    print(f"{args.html}: every <img>/<video>/<source> src decodes (data: URI or local file)")
    if args.check_only:
        return
    if not Path(CHROMIUM).exists() and not shutil.which("chromium"):
        sys.exit(f"error: no browser at {CHROMIUM}; run with --check-only")
    probe = probe_page(args.html, args.width, args.timeout)
    if probe is None:
        print("note: the browser probe gave no answer; static check only", file=sys.stderr)
    elif probe["broken"]:
        print(f"{args.html}: the browser could not show {probe['broken']}", file=sys.stderr)
        sys.exit(1)
    else:
        print(f"browser: {probe['images']} images shown, page {probe['height']} px high")
    height = min(args.max_height, (probe or {}).get("height") or args.max_height)
    out = args.out or args.html.with_suffix(".png")
    screenshot(args.html, out, args.width, height, args.timeout)
    shrink_png(out, args.max_kb)
    print(f"screenshot: {out} ({args.width} x {height}, {out.stat().st_size // 1024} KB)")


if __name__ == "__main__":
    main()
