"""The OpenAPI document of ``reloc serve``: what every endpoint takes and answers.

FastAPI writes the paths from the routes; this module gives them what it cannot see
(the routes read the raw request, so that a body is capped before it is parsed):

* ``localize_request``: the request of ``POST /v1/localize`` (a multipart form or a raw
  image, the settings as form fields or query parameters), its ranges generated from
  ``reloc.localization.settings.QUERY_SETTINGS`` as ``minimum`` / ``exclusiveMinimum`` /
  ``maximum`` (the same table the service checks them with);
* ``responses(ok, *statuses)``: an endpoint's answers for FastAPI's ``responses=``, the
  200 with its schema and each refusal with the error schema ``{"error", "where"[,
  "hint"]}`` and a description of when it is given;
* ``finish(document, token_required)``: applied to the whole document, so it covers every
  endpoint, also those added later: the schemas of this module as components, 401
  (with the bearer scheme) on every operation when the service has a token, and
  FastAPI's own 422 (request validation, for an endpoint with typed parameters)
  replaced by the error schema the app answers it with.

A new endpoint declares ``responses=responses(ITS_SCHEMA, 400, 503, ...)`` with the
statuses it gives (its answer's schema inline, or ``schema_ref`` of a ``SCHEMAS`` entry;
``descriptions`` says when it gives a status, if not as ``STATUS_DESCRIPTIONS`` does).
"""

from __future__ import annotations

import copy
import json
from typing import Any

from reloc.localization.settings import QUERY_SETTINGS, Setting

IMAGE_CONTENT_TYPES = ("image/png", "image/jpeg")


def _ref(name: str) -> dict[str, str]:
    return {"$ref": f"#/components/schemas/{name}"}


def _nullable(schema: dict[str, Any]) -> dict[str, Any]:
    return {"anyOf": [schema, {"type": "null"}]}


_NUMBER = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}


def _vec(n: int) -> dict[str, Any]:
    return {"type": "array", "items": _NUMBER, "minItems": n, "maxItems": n}


def _mat(n: int) -> dict[str, Any]:
    return {"type": "array", "items": _vec(n), "minItems": n, "maxItems": n}


def _obj(props: dict[str, Any], required: list[str] | None = None, *, extra: bool = False,
         description: str | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "object", "properties": props,
                           "required": list(props) if required is None else required,
                           "additionalProperties": extra}
    if description:
        out["description"] = description
    return out


ERROR = _obj({"error": {"type": "string", "description": "what is wrong"},
              "where": {"type": ["string", "null"],
                        "description": "the field, header, file or path at fault"},
              "hint": {"type": "string", "description": "what to do"}},
             required=["error", "where"],
             description="Every answer other than 200.")

_RELATIVE = {"rotation_deg": _NUMBER, "axis": _vec(3), "quat_xyzw": _vec(4),
             "translation_dir": _vec(3), "n_inliers": _INT, "degenerate": _BOOL}

LOCALIZATION = _obj({
    "status": {"enum": ["localized", "no_match"]},
    "reason": {"type": "string", "description": "why not localized ('' when localized)"},
    "image": _STR,
    "timestamp": {"type": ["number", "null"]},
    "best_frame": _nullable(_obj({"index": _INT, "timestamp": _NUMBER, "rgb": _STR,
                                  "map_frame": _INT, "recording": _STR, "shard": _STR},
                                 required=["index", "timestamp", "rgb", "map_frame",
                                           "recording"])),
    "n_keypoints": _INT, "n_matches": _INT, "n_inliers": _INT, "n_inliers_best_view": _INT,
    "match_ratio": _NUMBER, "n_candidates": _INT, "n_verified": _INT, "n_local_frames": _INT,
    "accepted_by": {"enum": ["local_map", "best_view", None]},
    "checks": _nullable({"type": "object", "additionalProperties": _NUMBER,
                         "description": "the acceptance figures of the pose"}),
    "homography": _nullable(_obj({**_RELATIVE, "H": {"type": "array", "items": _vec(3),
                                                     "minItems": 3, "maxItems": 3}},
                                 required=list(_RELATIVE))),
    "essential": _nullable(_obj(_RELATIVE)),
    "homography_vs_essential_deg": {"type": ["number", "null"]},
    "pose": _nullable(_obj({"t_world_cam": _vec(3), "quat_world_cam_xyzw": _vec(4),
                            "reproj_rmse_px": {"type": ["number", "null"]},
                            "position_std_m": {"type": ["number", "null"]},
                            "rotation_std_deg": {"type": ["number", "null"]},
                            "position_cov_m2": _nullable(_mat(3)),
                            "pose_cov": _nullable(_mat(6)),
                            "relative_rotation_deg": {"type": ["number", "null"]}},
                           description="camera to world (TUM convention); pose_cov: order x y "
                                       "z rx ry rz, world frame, m^2 and rad^2")),
    "distance_m": {"type": ["number", "null"]},
    "distance_source": {"enum": ["query_depth", "map_points", None]},
    "distance_centre_m": {"type": ["number", "null"]},
    "gt": _nullable({"type": "object", "additionalProperties": {"type": ["number", "null"]}}),
    "timings_ms": _obj({**{k: _NUMBER for k in ("extract", "retrieve", "match", "verify",
                                                 "pose", "total")},
                        "retrieve_shards": {"type": "object",
                                            "additionalProperties": _NUMBER}},
                       required=["extract", "retrieve", "match", "verify", "pose", "total"]),
}, description="The object of reloc query --json (docs/cli.md, 'JSON output of reloc query').")

HEALTH = _obj({
    "status": {"enum": ["ready", "loading", "failed", "replacing a worker"]},
    "admitted": {"type": "integer", "minimum": 0, "description": "requests running or queued"},
    "capacity": {"type": "integer", "minimum": 1, "description": "workers + queue"},
    "workers": {"type": "integer", "minimum": 1},
    "workers_ready": {"type": "integer", "minimum": 0},
    "worker_mode": {"enum": ["processes", "threads"]},
    "worker_pids": {"type": "array", "items": _INT},
    "error": {"type": "string", "description": "why the map could not be loaded"},
}, required=["status", "admitted", "capacity", "workers", "workers_ready", "worker_mode",
             "worker_pids"])

_CAMERA = _obj({"fx": _NUMBER, "fy": _NUMBER, "cx": _NUMBER, "cy": _NUMBER, "dist": _vec(5),
                "width": _INT, "height": _INT, "name": _STR},
               required=["fx", "fy", "cx", "cy", "dist", "width", "height", "name"], extra=True)

MAP_INFO = _obj({"path": _STR, "format_version": _INT, "n_frames": _INT, "n_heldout": _INT,
                 "n_features": _INT, "camera": _CAMERA, "recordings": {"type": "array"}},
                extra=True,
                description="What reloc info --json says about the map (docs/cli.md); its "
                            "camera is the map's (reloc serve --camera may query with another).")

TRACKED_FRAME = _obj({
    "session": _STR,
    "timestamp": {"type": ["number", "null"]},
    "image": _STR,
    "status": {"enum": ["tracked", "relocalized", "lost"]},
    "reason": {"type": ["string", "null"]},
    "t_world_cam": _nullable(_vec(7)),
    "position_cov_m2": _nullable(_mat(3)),
    "n_keypoints": _INT, "n_inliers": _INT, "n_local_frames": _INT,
    "gt": _nullable({"type": "object", "additionalProperties": {"type": ["number", "null"]}}),
    "timings_ms": {"type": "object", "additionalProperties": _NUMBER},
}, description="A frames.jsonl object of reloc track (docs/cli.md) and its session.")

TRACK_ENDED = _obj({"session": _STR, "ended": {"const": True}})

SCHEMAS = {"Error": ERROR, "Localization": LOCALIZATION, "Health": HEALTH, "MapInfo": MAP_INFO,
           "TrackedFrame": TRACKED_FRAME, "TrackEnded": TRACK_ENDED}

_RETRY_AFTER = {"Retry-After": {"description": "seconds to wait before retrying",
                                "schema": {"type": "integer", "minimum": 0}}}

#: When each refusal is given (the description of its status in the document).
STATUS_DESCRIPTIONS: dict[int, str] = {
    400: "not a readable image, or a malformed multipart form",
    404: "no such tracking session",
    401: "a missing or wrong bearer token (the service was started with --token-file)",
    413: "the body is larger than reloc serve's --max-body-mb",
    415: "a content type other than multipart/form-data, image/png or image/jpeg",
    422: "an image of another size than the camera's, an unknown field or setting, one "
         "given twice (in the query string, or in the form), or a value out of its range",
    503: "the map is loading or could not be loaded, the service is busy (--workers running "
         "and --queue waiting), a worker died with the request, or the service is stopping",
    504: "no answer within reloc serve's --timeout-s",
}


def _json(schema: dict[str, Any]) -> dict[str, Any]:
    return {"application/json": {"schema": schema}}


def responses(ok: dict[str, Any] | None, *statuses: int, ok_description: str = "the answer",
              descriptions: dict[int, str] | None = None) -> dict[int, dict[str, Any]]:
    """FastAPI ``responses=``: 200 with the schema ``ok`` (a schema, or ``schema_ref`` of a
    ``SCHEMAS`` entry) and each of ``statuses`` with the error schema, described by
    ``descriptions`` or else ``STATUS_DESCRIPTIONS``."""
    out: dict[int, dict[str, Any]] = {}
    if ok is not None:
        out[200] = {"description": ok_description, "content": _json(ok)}
    for status in statuses:
        text = (descriptions or {}).get(status) or STATUS_DESCRIPTIONS[status]
        out[status] = {"description": text, "content": _json(_ref("Error"))}
        if status == 503:
            out[status]["headers"] = copy.deepcopy(_RETRY_AFTER)
    return out


def schema_ref(name: str) -> dict[str, str]:
    """A reference to ``SCHEMAS[name]`` (a component of the document)."""
    if name not in SCHEMAS:
        raise KeyError(name)
    return _ref(name)


def setting_schema(setting: Setting) -> dict[str, Any]:
    """The JSON schema of one ``QUERY_SETTINGS`` entry: its type and range."""
    text = f"{setting.help} Default: reloc serve's option of that name ({setting.default})."
    if setting.kind is bool:
        return {"type": "boolean", "description": text}
    out: dict[str, Any] = {"type": "integer" if setting.kind is int else "number",
                           "description": text}
    if setting.low is not None:
        out["exclusiveMinimum" if setting.low_open else "minimum"] = setting.low
    if setting.high is not None:
        out["maximum"] = setting.high
    return out


def query_fields() -> dict[str, dict[str, Any]]:
    """The fields of a query besides the image: ``name``, ``timestamp`` and the settings."""
    return {"name": {"type": "string", "description": "echoed as 'image' in the answer "
                                                      "(default: the upload's file name)"},
            "timestamp": {"type": "number", "description": "the query's time in seconds "
                                                           "(default: from the name)"},
            **{name: setting_schema(s) for name, s in QUERY_SETTINGS.items()}}


def localize_request(fields: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """``openapi_extra`` of ``POST /v1/localize`` (``fields``: ``query_fields()``), or of an
    endpoint that takes an image with other fields: the body and the query parameters."""
    fields = query_fields() if fields is None else fields
    form = {"type": "object", "required": ["image"], "additionalProperties": False,
            "properties": {"image": {"type": "string", "format": "binary",
                                     "description": "the image, of the size of the "
                                                    "server's camera (GET /v1/map)"},
                           **fields}}
    return {
        "parameters": [{"name": k, "in": "query", "required": False, "schema": v,
                        "description": v["description"] + " (a form field of the same name "
                                                          "overrides it)"}
                       for k, v in fields.items()],
        "requestBody": {"required": True, "content": {
            "multipart/form-data": {
                "schema": form,
                "encoding": {"image": {"contentType": ", ".join(IMAGE_CONTENT_TYPES)}}},
            **{t: {"schema": {"type": "string", "format": "binary"}}
               for t in IMAGE_CONTENT_TYPES},
        }},
    }


SESSION_PARAMETER = {"name": "session", "in": "path", "required": True,
                     "schema": {"type": "string", "pattern": "^[A-Za-z0-9_.-]{1,64}$"},
                     "description": "the session: 1-64 letters, digits, '_', '.' or '-'"}


def track_request() -> dict[str, Any]:
    """``openapi_extra`` of ``POST /v1/track/{session}``: the image, ``name`` and
    ``timestamp`` (no settings); the session parameter is FastAPI's (``finish`` gives it
    ``SESSION_PARAMETER``'s schema)."""
    fields = {k: v for k, v in query_fields().items() if k in ("name", "timestamp")}
    return localize_request(fields)


_UNAUTHORIZED = {"description": STATUS_DESCRIPTIONS[401], "content": _json(_ref("Error")),
                 "headers": {"WWW-Authenticate": {"schema": {"const": "Bearer"}}}}


def finish(document: dict[str, Any], token_required: bool) -> dict[str, Any]:
    """``document`` (FastAPI's) with this module's schemas as components, FastAPI's
    request-validation 422 replaced by the error schema, and with ``token_required``
    the bearer scheme and 401 on every operation."""
    doc = copy.deepcopy(document)
    components = doc.setdefault("components", {})
    schemas = components.setdefault("schemas", {})
    schemas.update(copy.deepcopy(SCHEMAS))
    for path_item in doc.get("paths", {}).values():
        for operation in path_item.values():
            answers = operation.setdefault("responses", {})
            fastapi_422 = answers.get("422", {}).get("content", {}).get(
                "application/json", {}).get("schema", {})
            if fastapi_422.get("$ref", "").endswith("/HTTPValidationError"):
                answers["422"] = {"description": "a parameter of the wrong type or out of "
                                                 "its range",
                                  "content": _json(_ref("Error"))}
            for param in operation.get("parameters", []):
                if param.get("in") == "path" and param.get("name") == "session":
                    param.update(copy.deepcopy(SESSION_PARAMETER))
            if token_required:
                answers["401"] = copy.deepcopy(_UNAUTHORIZED)
                operation["security"] = [{"bearer": []}]
    if "/HTTPValidationError" not in json.dumps(doc.get("paths", {})):
        for name in ("HTTPValidationError", "ValidationError"):
            schemas.pop(name, None)
    if token_required:
        components.setdefault("securitySchemes", {})["bearer"] = {
            "type": "http", "scheme": "bearer",
            "description": "the token in reloc serve's --token-file"}
    return doc
