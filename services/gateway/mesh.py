"""``GET /persons/{id}/mesh`` and ``GET /mesh/faces``: SMPL meshes when the gateway has a model.

The gateway loads the user's licensed SMPL file once (``--smpl-model PATH`` or
``$FREECAP_SMPL_MODEL``; never shipped, never downloaded). A person's mesh is the model's linear
blend skinning (:meth:`freecap_core.smpl_model.SmplModel.forward`) of the person's latest result
(θ, T, β as published by the solver): (V, 3) vertices, metres, world (= LiDAR) frame, computed at
the first request after each new result and cached until the next.

Wire format (``?format=bin``, the default; ``?format=json`` gives plain JSON instead)::

    uint32 little-endian  H: length of the JSON header in bytes (a multiple of 4)
    H bytes               UTF-8 JSON header, space padded: {"kind", "dtype", "shape", ...}
    rest                  the array, C order, dtype "<f4" (vertices) or "<u4" (faces)

so a browser reads it as ``new Float32Array(buf, 4 + H)``. The vertex header also holds ``id``,
``t`` (LiDAR-clock time of the result, s), ``units`` "m" and ``frame`` "world".
Without a model both routes answer 404 with the reason; a result without β (the solver ran
without the model) answers 409.
"""

from __future__ import annotations

import json
import struct
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Path, Query
from fastapi.responses import Response

from .deps import StateDep

router = APIRouter(tags=["mesh"])

NO_MODEL = ("no SMPL model loaded: start the gateway with --smpl-model PATH (or set FREECAP_SMPL_MODEL) "
            "pointing at your licensed SMPL file (FreeCap does not ship SMPL)")
_BIN = {200: {"content": {"application/octet-stream": {}, "application/json": {}}}}


def pack_array(header: dict, array: np.ndarray) -> bytes:
    """``uint32 H`` + ``H`` bytes of space-padded JSON header + the array's little-endian bytes."""
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 4)
    return struct.pack("<I", len(h)) + h + np.ascontiguousarray(array).tobytes()


def unpack_array(data: bytes) -> tuple[dict, np.ndarray]:
    """Inverse of :func:`pack_array` -> (header, array of ``header["dtype"]`` and ``header["shape"]``)."""
    (n,) = struct.unpack_from("<I", data, 0)
    header = json.loads(data[4: 4 + n].decode())
    arr = np.frombuffer(data, dtype=np.dtype(header["dtype"]), offset=4 + n).reshape(header["shape"])
    return header, arr


def _model(state):
    m = state.smpl_model
    if m is None:
        raise HTTPException(status_code=404, detail=NO_MODEL)
    return m


def person_vertices(state, person_id: int) -> tuple[float, np.ndarray]:
    """(t, (V, 3) float32 vertices, metres, world) of the person's latest result; cached per result."""
    from freecap_core.errors import ShapeError

    model = _model(state)
    with state.lock:
        rec = state.persons.get(person_id)
        pose = None if rec is None else rec["pose"]
    if pose is None:
        raise HTTPException(status_code=404, detail=f"person {person_id} is not tracked on site {state.site!r} "
                                                    "(GET /persons lists the ids)")
    hit = state.mesh_cache.get(person_id)
    if hit is not None and hit[0] == pose["t"]:
        return hit[0], hit[1]
    if pose["betas"] is None:
        raise HTTPException(status_code=409, detail=f"person {person_id}'s result has no betas: the solver runs "
                                                    "without an SMPL model (start it with --smpl-model too)")
    try:
        v, _ = model.forward(np.asarray(pose["theta"]), np.asarray(pose["trans"]), np.asarray(pose["betas"]))
    except ShapeError as exc:
        raise HTTPException(status_code=409, detail=f"person {person_id}: {exc} (solver and gateway must use "
                                                    "the same SMPL model)") from None
    v = np.ascontiguousarray(v, dtype="<f4")
    v.setflags(write=False)
    state.mesh_cache[person_id] = (pose["t"], v)
    if len(state.mesh_cache) > 2048:
        state.mesh_cache.clear()
    return pose["t"], v


@router.get("/persons/{person_id}/mesh", response_class=Response, responses={
    **_BIN, 404: {"description": "no SMPL model loaded, or person never seen"},
    409: {"description": "the person's result has no betas (solver without the model)"}},
    summary="Latest SMPL mesh vertices (V, 3) float32, metres, world frame")
def person_mesh(person_id: Annotated[int, Path(ge=0, description="LiDAR track id")], state: StateDep,
                format: Annotated[Literal["bin", "json"], Query(description="bin: header + float32; json")] = "bin",
                ) -> Response:
    t, v = person_vertices(state, person_id)
    header = {"kind": "vertices", "id": person_id, "t": t, "dtype": "<f4", "shape": list(v.shape),
              "units": "m", "frame": "world"}
    hdrs = {"Cache-Control": "no-store", "X-FreeCap-T": f"{t:.6f}"}
    if format == "json":
        return Response(json.dumps({**header, "vertices": v.tolist()}), media_type="application/json", headers=hdrs)
    return Response(pack_array(header, v), media_type="application/octet-stream", headers=hdrs)


@router.get("/mesh/faces", response_class=Response, responses={
    **_BIN, 404: {"description": "no SMPL model loaded, or the model file has no faces 'f'"}},
    summary="The model's triangles (F, 3) uint32 vertex indices (fetch once)")
def mesh_faces(state: StateDep,
               format: Annotated[Literal["bin", "json"], Query(description="bin: header + uint32; json")] = "bin",
               ) -> Response:
    m = _model(state)
    if m.faces is None:
        raise HTTPException(status_code=404, detail="the SMPL model file has no faces array 'f': "
                                                    "vertices only (GET /persons/{id}/mesh)")
    f = np.ascontiguousarray(m.faces, dtype="<u4")
    header = {"kind": "faces", "dtype": "<u4", "shape": list(f.shape), "vertices": int(m.num_vertices)}
    hdrs = {"Cache-Control": "max-age=3600"}
    if format == "json":
        return Response(json.dumps({**header, "faces": f.tolist()}), media_type="application/json", headers=hdrs)
    return Response(pack_array(header, f), media_type="application/octet-stream", headers=hdrs)


__all__ = ["router", "pack_array", "unpack_array", "person_vertices", "NO_MODEL"]
