"""Loads a flywheel episode file with Rerun's own MCAP loader (rerun-sdk 0.41,
`rerun.chunk.McapReader`) and prints, as JSON, what Rerun made of its standard
channels: the components per entity (a protobuf channel Rerun decodes becomes
`foxglove.JointStates:message`, an image `EncodedImage:blob`; a JSON one stays an
opaque `McapMessage:data`), the joint states it decoded, in time order, and the
sha256 of each image it decoded, sorted.
"""

import hashlib
import json
import sys

import rerun as rr


def blob_bytes(value):
    while isinstance(value, list) and len(value) == 1 and isinstance(value[0], (list, bytes)):
        value = value[0]
    return bytes(value)


def main(path):
    columns = {}
    for chunk in rr.chunk.McapReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        for field in batch.schema:
            component = (field.metadata or {}).get(b"rerun:component", b"").decode()
            if component:
                values = batch.column(field.name).to_pylist()
                columns.setdefault((chunk.entity_path, component), []).extend(values)
    joint_states = []
    for row in columns.get(("/joint_states", "foxglove.JointStates:message"), []):
        for message in row or []:
            stamp = message["timestamp"]
            joint_states.append(
                {
                    "sec": stamp["seconds"],
                    "nsec": stamp["nanos"],
                    "names": [j["name"] for j in message["joints"]],
                    "positions": [j["position"] for j in message["joints"]],
                }
            )
    joint_states.sort(key=lambda m: (m["sec"], m["nsec"]))
    images = sorted(
        hashlib.sha256(blob_bytes(row)).hexdigest()
        for row in columns.get(("/camera", "EncodedImage:blob"), [])
    )
    media_types = sorted(
        {m for row in columns.get(("/camera", "EncodedImage:media_type"), []) for m in (row if isinstance(row, list) else [row])}
    )
    json.dump(
        {
            "components": sorted(f"{entity} {component}" for entity, component in columns),
            "joint_states": joint_states,
            "images": images,
            "media_types": media_types,
        },
        sys.stdout,
    )


if __name__ == "__main__":
    main(sys.argv[1])
