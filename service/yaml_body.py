"""``POST /v1/studies`` with a YAML body: the study file as it is (``dfsm run`` reads the same).

A pure ASGI middleware: a request to ``/v1/studies`` whose ``Content-Type`` is YAML
(``application/yaml``, ``application/x-yaml``, ``text/yaml``, ``text/x-yaml``) is parsed with
``yaml.safe_load`` and handed to the route as the JSON ``{"spec": <document>}`` (or the document
itself when it already has a ``spec`` key: ``{spec: ..., name: ...}``). Bad YAML, a document
that is not a mapping, or a body above :data:`MAX_YAML_BYTES` is a 422/413 naming the body.
Every other request passes through untouched.
"""
from __future__ import annotations

import json

__all__ = ["YamlBodyMiddleware", "YAML_TYPES", "MAX_YAML_BYTES"]

YAML_TYPES = ("application/yaml", "application/x-yaml", "text/yaml", "text/x-yaml")
#: Largest YAML study document accepted [bytes].
MAX_YAML_BYTES = 1 << 20
_PATHS = ("/v1/studies", "/v1/studies/")


def _loader():
    """``yaml.SafeLoader`` without aliases: ``*ref`` nodes could make a small body expand to an
    exponentially large document (a study file has no use for them)."""
    import yaml

    class NoAliasLoader(yaml.SafeLoader):
        def compose_node(self, parent, index):
            if self.check_event(yaml.events.AliasEvent):
                ev = self.peek_event()
                raise yaml.composer.ComposerError(None, None, "YAML aliases (*name) are not allowed in a study",
                                                  ev.start_mark)
            return super().compose_node(parent, index)

    return NoAliasLoader


async def _answer(scope, receive, send, code: int, detail: str) -> None:
    from .problems import problem_response

    await problem_response(code, detail, field="body")(scope, receive, send)


class YamlBodyMiddleware:
    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] != "POST" or scope["path"] not in _PATHS:
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        ctype = headers.get(b"content-type", b"").decode("latin-1").split(";")[0].strip().lower()
        if ctype not in YAML_TYPES:
            return await self.app(scope, receive, send)
        chunks, size = [], 0
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            chunk = msg.get("body", b"")
            size += len(chunk)
            if size > MAX_YAML_BYTES:
                return await _answer(scope, receive, send, 413, f"body: a YAML study is at most {MAX_YAML_BYTES} bytes")
            chunks.append(chunk)
            if not msg.get("more_body"):
                break
        import yaml

        try:
            doc = yaml.load(b"".join(chunks).decode("utf-8"), Loader=_loader())  # noqa: S506 - a SafeLoader
        except (yaml.YAMLError, UnicodeDecodeError) as exc:
            return await _answer(scope, receive, send, 422, f"body: not valid YAML ({' '.join(str(exc).split())})")
        if not isinstance(doc, dict):
            return await _answer(scope, receive, send, 422, "body: a YAML study must be a mapping (the study file's fields, or "
                                            "{spec: ..., name: ...})")
        payload = json.dumps(doc if "spec" in doc else {"spec": doc}, default=str).encode()
        new_headers = [(k, v) for k, v in scope["headers"] if k not in (b"content-type", b"content-length")]
        new_headers += [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode())]
        sent = {"done": False}

        async def replay():
            if sent["done"]:
                return await receive()
            sent["done"] = True
            return {"type": "http.request", "body": payload, "more_body": False}

        return await self.app({**scope, "headers": new_headers}, replay, send)
