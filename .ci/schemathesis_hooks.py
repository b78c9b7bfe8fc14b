"""Schemathesis hooks for .ci/schemathesis: data the schema cannot express.

A frame image must be a decodable image of a face, and a session body a mesh that builds: random bytes and random
meshes are rightly refused (422), so without these hooks every positive case of those operations is refused and the
handlers' success paths go untested. Positive cases of the image operations send a real frame of the sample clip
(schemathesis's own bytes still go out in its negative cases); half the positive session bodies (chosen by the case's
own data, so a run repeats) are a small sample session, the other half what schemathesis drew.

Tracks that the contract run creates on the one shared session are deleted again at once (a session holds at most 64
tracks, and the run creates more than that), and each DELETE of the spare session or track deletes one made for it
just before (so the shared session and track stay). Half the positive track bodies and clip queries are ones the shared lk session and its two kept frames can
serve (landmarks-only fields, ranges past frame 2 and `encoding: rig` on a mesh without targets are rightly refused).
"""

import json
import os
import urllib.request

import schemathesis

BASE = os.environ["VISAGE_BASE"]
AUTH = os.environ["VISAGE_AUTH"]
SESSION = os.environ["VISAGE_SESSION_ID"]
SPARE_TRACK = os.environ["VISAGE_SPARE_TRACK_ID"]
SPARE_SESSION = os.environ["VISAGE_SPARE_SESSION_ID"]


def _call(method, path):
    req = urllib.request.Request(BASE + path, method=method, headers={"authorization": AUTH})
    with urllib.request.urlopen(req, timeout=60) as r:
        return r.read()


# a frame of the procedural sample's clip: the shared session's reference image size, with a face on it
FRAME = _call("GET", "/v1/samples/procedural/frames/3.png")

IMAGE_OPERATIONS = {
    "POST /v1/landmarks",
    "POST /v1/sessions/{id}/tracks/{track}/frames",
    "POST /v1/sessions/{id}/tracks/{track}/animation",
}


def _coin(case):
    """A fair coin decided by the case's drawn data, so the same seed gives the same run."""
    return len(repr((case.body, case.query, case.path_parameters))) % 2 == 0


def _positive(case):
    """Whether schemathesis meant `case` to be valid (its negative cases break the schema on purpose)."""
    meta = case.meta
    return meta is not None and meta.generation.mode.value == "positive"


@schemathesis.hook
def map_case(ctx, case):
    label = case.operation.label
    if not _positive(case):
        return case
    if label in IMAGE_OPERATIONS:
        if case.media_type in ("image/png", "image/jpeg"):
            case.media_type = "image/png"
            case.body = FRAME
        elif case.media_type == "multipart/form-data":
            case.body = {"frame0": FRAME}
            case.multipart_content_types = {"frame0": "image/png"}
    elif label == "POST /v1/sessions" and case.media_type == "application/json" and _coin(case):
        case.body = {"sample": "procedural", "vertices": 600}
    elif label == "POST /v1/sessions/{id}/tracks" and _coin(case):
        # the shared session is an lk one: landmarks-only fields are rightly refused there
        case.body = {"method": "lk"}
        case.media_type = "application/json"
    elif label == "GET /v1/sessions/{id}/tracks/{track}/animation" and _coin(case) and case.query:
        # the shared track keeps frames 1 and 2, and its session has no morph targets for encoding rig
        for k in ("from", "to"):
            case.query.pop(k, None)
        if case.query.get("encoding") == "rig":
            case.query.pop("encoding")
    return case


def _fresh_track():
    return json.loads(_call("POST", f"/v1/sessions/{SESSION}/tracks"))["id"]


def _fresh_session():
    req = urllib.request.Request(
        BASE + "/v1/sessions",
        method="POST",
        data=json.dumps({"sample": "procedural", "vertices": 600}).encode(),
        headers={"authorization": AUTH, "content-type": "application/json"},
    )
    with urllib.request.urlopen(req, timeout=60) as r:
        return json.loads(r.read())["id"]


# each DELETE of a spare deletes a session or track made for it just now, so every delete reaches the handler
SPARES = {
    "DELETE /v1/sessions/{id}/tracks/{track}": ("track", SPARE_TRACK, _fresh_track),
    "DELETE /v1/sessions/{id}": ("id", SPARE_SESSION, _fresh_session),
}


@schemathesis.hook
def before_call(ctx, case, kwargs):
    spare = SPARES.get(case.operation.label)
    if spare is None:
        return
    name, value, make = spare
    if case.path_parameters.get(name) != value:
        return
    try:
        fresh = make()
    except OSError:
        return  # the delete then answers what it answers for the spare
    case.path_parameters[name] = fresh
    if "url" in kwargs:
        kwargs["url"] = kwargs["url"].replace(value, fresh)


@schemathesis.hook
def after_call(ctx, case, response):
    if (
        case.operation.label == "POST /v1/sessions/{id}/tracks"
        and response.status_code == 201
        and case.path_parameters.get("id") == SESSION
    ):
        track = response.json()["id"]
        try:
            _call("DELETE", f"/v1/sessions/{SESSION}/tracks/{track}")
        except OSError:
            pass


@schemathesis.hook
def before_add_examples(ctx, examples):
    # an image body has no example the schema could hold: the examples phase sends the sample frame
    for case in examples:
        if case.operation.label in IMAGE_OPERATIONS:
            if case.media_type == "multipart/form-data":
                case.body = {"frame0": FRAME}
                case.multipart_content_types = {"frame0": "image/png"}
            else:
                case.media_type = "image/png"
                case.body = FRAME
