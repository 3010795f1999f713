"""Test helpers for the page's server: an in-process ASGI client and a tiny PNG of a huge image
(used by tests/test_serve.py and the fault census)."""

import json


def big_png(h: int, w: int) -> bytes:
    """A valid 1-bit palette PNG of h x w (a few KB for 20000x20000: decoded, ~0.4 GB of pixels)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    row, packer = b"\x00" + bytes((w + 7) // 8), zlib.compressobj(9)
    idat = b"".join(packer.compress(row) for _ in range(h)) + packer.flush()
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 1, 3, 0, 0, 0))
            + chunk(b"PLTE", b"\x00\x00\x00\xff\xff\xff") + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


class Asgi:
    """Calls the page's ASGI app in process: no HTTP client needed, and any unhandled exception
    (what would be a 500 and a traceback in the log) is raised into the test."""

    def __init__(self, app):
        self.app = app

    def __call__(self, method: str, path: str, query: dict | None = None, body: bytes = b"",
                 headers: dict | None = None, chunks: list[bytes] | None = None) -> tuple[int, dict, int]:
        """(status, JSON answer, request chunks the app read)."""
        import urllib.parse

        import anyio

        parts = list(chunks) if chunks is not None else [body]
        read, sent = [0], []
        headers = dict(headers or {})
        if chunks is None:
            headers.setdefault("content-length", str(len(body)))

        async def receive():
            if parts:
                read[0] += 1
                part = parts.pop(0)
                return {"type": "http.request", "body": part, "more_body": bool(parts)}
            return {"type": "http.disconnect"}

        async def send(message):
            sent.append(message)

        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method,
                 "scheme": "http", "path": path, "raw_path": path.encode(), "root_path": "",
                 "query_string": urllib.parse.urlencode(query or {}).encode(),
                 "headers": [(k.lower().encode(), v.encode("latin-1")) for k, v in headers.items()],
                 "client": ("127.0.0.1", 5000), "server": ("127.0.0.1", 8765)}
        anyio.run(self.app, scope, receive, send)
        status = next(m["status"] for m in sent if m["type"] == "http.response.start")
        answer = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
        return status, json.loads(answer), read[0]
