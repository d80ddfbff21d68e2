"""The JSON Schema of a study and the README reference generated from it."""
from __future__ import annotations

import json
from typing import Any, Mapping

from .study import StudySpec

# ----------------------------------------------------------------------------- schema and reference
def _inline(schema: Any, defs: Mapping[str, Any]) -> Any:
    if isinstance(schema, dict):
        if "$ref" in schema and len(schema) == 1:
            return _inline(defs[schema["$ref"].rsplit("/", 1)[-1]], defs)
        if "$ref" in schema:
            rest = {k: _inline(v, defs) for k, v in schema.items() if k != "$ref"}
            return {**_inline(defs[schema["$ref"].rsplit("/", 1)[-1]], defs), **rest}
        return {k: _inline(v, defs) for k, v in schema.items() if k != "$defs"}
    if isinstance(schema, list):
        return [_inline(v, defs) for v in schema]
    return schema


def study_json_schema(*, inline: bool = False) -> dict:
    """The JSON Schema of a study specification (``inline``: without ``$defs``/``$ref``)."""
    s = StudySpec.model_json_schema(mode="validation")
    return _inline(s, s.get("$defs", {})) if inline else s


def _type_name(prop: Mapping[str, Any]) -> str:
    if "enum" in prop:
        return " \\| ".join(json.dumps(v) for v in prop["enum"])
    if "const" in prop:
        return json.dumps(prop["const"])
    if "anyOf" in prop:
        names = [_type_name(p) for p in prop["anyOf"] if p.get("type") != "null"]
        return " \\| ".join(dict.fromkeys(names))
    t = prop.get("type")
    if t == "array":
        if "prefixItems" in prop:
            return "list"
        items = prop.get("items") or {}
        return f"list of {_type_name(items)}" if items else "list"
    if t == "object":
        return "mapping"
    return {"number": "number", "integer": "integer", "string": "string", "boolean": "boolean"}.get(t, str(t or "any"))


def _default_text(v: Any) -> str:
    if v is None:
        return "null"
    return json.dumps(v).replace("|", "\\|")


def spec_reference_markdown() -> str:
    """The README's study-spec reference: every field with its type, unit, default and meaning,
    generated from :class:`StudySpec` (``dfsm spec reference`` prints it)."""
    s = study_json_schema(inline=True)
    rows: list[tuple[str, str, str, str, str]] = []

    def walk(node: Mapping[str, Any], prefix: str) -> None:
        for name, prop in (node.get("properties") or {}).items():
            path = f"{prefix}{name}"
            target = prop
            if "anyOf" in prop:
                objs = [p for p in prop["anyOf"] if p.get("type") == "object" and p.get("properties")]
                target = objs[0] if objs else prop
            items = prop.get("items") if prop.get("type") == "array" else None
            unit = prop.get("unit") or (target.get("unit") if isinstance(target, dict) else None) or ""
            desc = (prop.get("description") or target.get("description") or "")
            if unit and desc.endswith(f" [{unit}]"):
                desc = desc[: -len(unit) - 3] + "."
            desc = desc.replace("|", "\\|")
            default = _default_text(prop["default"]) if "default" in prop else ("required" if name in (
                node.get("required") or ()) else "")
            if target.get("type") == "object" and target.get("properties") and not target.get("additionalProperties",
                                                                                               False) is True:
                sub_default = "" if "default" not in prop or isinstance(prop.get("default"), dict) else default
                rows.append((path, "mapping", unit, sub_default, desc))
                walk(target, path + ".")
            elif isinstance(items, dict) and items.get("type") == "object" and items.get("properties"):
                rows.append((path, "list of mappings", unit, default if len(default) < 60 else "see text", desc))
                walk(items, path + "[].")
            else:
                rows.append((path, _type_name(prop), unit, default, desc))

    walk(s, "")
    lines = ["| field | type | unit | default | meaning |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| `{p}` | {t} | {u} | {('`' + d + '`') if d and d != 'required' else d} | {m} |"
              for p, t, u, d, m in rows]
    return "\n".join(lines) + "\n"
