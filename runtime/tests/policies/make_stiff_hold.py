"""Write ``stiff_hold.onnx``: ``hold.onnx`` with a 1.5 s clip and a servo gain schedule
(``marta.gain_profile``): the configured gains, the legs (toes aside) at P = 160 from 0.4 s,
back to the configured gains from 1.0 s. Run with the project's venv from this folder."""

import json

import onnx

CONFIGURED = [64] * 6 + [32] + [64] * 6 + [32] + [64] * 3 + [32] * 6 + [0, 0]
LEGS = [j for j in range(14) if j not in (6, 13)]
STIFF = [160 if j in LEGS else p for j, p in enumerate(CONFIGURED)]
PROFILE = {
    "phases": [
        {"name": "configured", "from_s": 0.0, "p_gain": CONFIGURED},
        {"name": "single_support", "from_s": 0.4, "p_gain": STIFF},
        {"name": "double_support", "from_s": 1.0, "p_gain": CONFIGURED},
    ]
}

m = onnx.load("hold.onnx")
props = {p.key: p.value for p in m.metadata_props}
props["marta.clip_duration_s"] = "1.5"
props["marta.gain_profile"] = json.dumps(PROFILE, separators=(",", ":"))
del m.metadata_props[:]
for k, v in props.items():
    m.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
onnx.save(m, "stiff_hold.onnx")
