"""Reads a flywheel episode file with the official MCAP reader (`mcap`) and its protobuf
decoder (`mcap-protobuf-support`), which builds a descriptor pool from each channel's
schema (the FileDescriptorSet) and decodes every message with it: a set that misses
an import, a schema name the set does not define, or a message that does not parse
fails here. Prints, as JSON, what it decoded of every channel:

    {"joint_states": [{"sec": 0, "nsec": 0, "names": [...], "positions": [...]}, ...],
     "steps": [{"step": 0, "observation": [...], ..., "predicted_action": null, ...}, ...],
     "camera": [{"sec": ..., "nsec": ..., "frame_id": ..., "format": ..., "data": "<hex sha256>"}],
     "encodings": {"/joint_states": ["protobuf", "protobuf", "foxglove.JointStates"], ...}}
"""

import hashlib
import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main(path):
    out = {"joint_states": [], "steps": [], "camera": [], "encodings": {}}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            out["encodings"][channel.topic] = [channel.message_encoding, schema.encoding, schema.name]
        for _schema, channel, _message, decoded in reader.iter_decoded_messages(
            topics=["/joint_states", "/step", "/camera"]
        ):
            if channel.topic == "/step":
                out["steps"].append(
                    {
                        "step": decoded.step,
                        "observation": list(decoded.observation),
                        "action": list(decoded.action),
                        "predicted_action": list(decoded.predicted_action.values)
                        if decoded.HasField("predicted_action")
                        else None,
                        "joints": list(decoded.joints),
                        "reward_stage": decoded.reward_stage,
                        "idle": decoded.idle,
                        "perturbed": decoded.perturbed,
                        "paused": decoded.paused,
                        "action_variance": decoded.action_variance if decoded.HasField("action_variance") else None,
                        "coordinate_variance": list(decoded.coordinate_variance),
                    }
                )
            elif channel.topic == "/joint_states":
                out["joint_states"].append(
                    {
                        "sec": decoded.timestamp.seconds,
                        "nsec": decoded.timestamp.nanos,
                        "names": [j.name for j in decoded.joints],
                        "positions": [j.position for j in decoded.joints],
                    }
                )
            else:
                out["camera"].append(
                    {
                        "sec": decoded.timestamp.seconds,
                        "nsec": decoded.timestamp.nanos,
                        "frame_id": decoded.frame_id,
                        "format": decoded.format,
                        "data": hashlib.sha256(decoded.data).hexdigest(),
                    }
                )
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
