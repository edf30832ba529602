#!/usr/bin/env python3
"""Make the small ONNX test policies of runtime/tests/policies/ with the `onnx` package.

Each carries the contract metadata the runtime prints for the robot config
(`marta policy contract --rate 100 --json`), so the contract has one source of truth:

    cargo run -p marta-cli -- policy contract --rate 100 > /tmp/contract.json
    .venv/bin/python scripts/make_test_policies.py --contract /tmp/contract.json --out runtime/tests/policies

A runtime test checks the committed files still match the config and says to rerun
this when they do not.
"""
import argparse
import json
import pathlib

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 17
# IR 8 is what opset 17 came with; onnx 1.23 would write IR 14, which onnxruntime 1.31 refuses.
IR_VERSION = 8


def actor(name, weights, acts, obs_size, metadata, final="Tanh"):
    """A chain of Gemm (transB=1, like torch.nn.Linear) layers with activations."""
    nodes, inits = [], []
    cur = "obs"
    for k, (w, b) in enumerate(weights):
        inits += [numpy_helper.from_array(w.astype(np.float32), f"w{k}"),
                  numpy_helper.from_array(b.astype(np.float32), f"b{k}")]
        nodes.append(helper.make_node("Gemm", [cur, f"w{k}", f"b{k}"], [f"h{k}"], transB=1))
        cur = f"h{k}"
        act = acts[k] if k < len(weights) - 1 else final
        if act:
            nodes.append(helper.make_node(act, [cur], [f"{cur}_{act.lower()}"]))
            cur = f"{cur}_{act.lower()}"
    nodes.append(helper.make_node("Identity", [cur], ["action"]))
    out_size = weights[-1][0].shape[0]
    graph = helper.make_graph(
        nodes, name,
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", obs_size])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", out_size])],
        inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="make_test_policies")
    model.ir_version = IR_VERSION
    for k, v in metadata.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.checker.check_model(model)
    return model


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--contract", type=pathlib.Path, required=True, help="JSON of `marta policy contract`")
    ap.add_argument("--out", type=pathlib.Path, required=True)
    args = ap.parse_args()
    c = json.loads(args.contract.read_text())
    md, n_obs, n_act = c["metadata"], c["obs_size"], c["action_size"]
    centre, half = np.array(c["action_centre_rad"]), np.array(c["action_half_range_rad"])
    neutral = np.array(c["neutral_pose_rad"])
    rng = np.random.default_rng(0)
    args.out.mkdir(parents=True, exist_ok=True)

    def save(model, name):
        onnx.save(model, str(args.out / name))
        print(args.out / name)

    # hold: ignores the observation and commands the neutral pose (tanh(atanh(a)) = a).
    a_neutral = np.clip((neutral - centre) / half, -0.999, 0.999)
    hold = [(rng.normal(0, 0.1, (64, n_obs)), np.zeros(64)), (np.zeros((n_act, 64)), np.arctanh(a_neutral))]
    save(actor("hold", hold, ["Relu"], n_obs, md), "hold.onnx")

    # mlp_2x512: the thesis's actor size (Table 3: 2 x 512 ReLU), random weights, for the bench.
    big = [(rng.normal(0, 1 / np.sqrt(n_obs), (512, n_obs)), rng.normal(0, 0.01, 512)),
           (rng.normal(0, 1 / np.sqrt(512), (512, 512)), rng.normal(0, 0.01, 512)),
           (rng.normal(0, 1 / np.sqrt(512), (n_act, 512)), rng.normal(0, 0.01, n_act))]
    save(actor("mlp_2x512", big, ["Relu", "Relu"], n_obs, md), "mlp_2x512.onnx")

    # leaky: a graph the MLP evaluator does not take (LeakyRelu): runs on tract.
    leaky = [(rng.normal(0, 0.1, (32, n_obs)), np.zeros(32)), (np.zeros((n_act, 32)), np.arctanh(a_neutral))]
    save(actor("leaky", leaky, ["LeakyRelu"], n_obs, md), "leaky.onnx")

    # nan: emits NaN on every joint.
    nan = [(rng.normal(0, 0.1, (16, n_obs)), np.zeros(16)), (np.zeros((n_act, 16)), np.full(n_act, np.nan))]
    save(actor("nan", nan, ["Relu"], n_obs, md), "nan.onnx")

    # wrong_obs: 100 inputs instead of the contract's.
    wrong = [(rng.normal(0, 0.1, (16, 100)), np.zeros(16)), (np.zeros((n_act, 16)), np.zeros(n_act))]
    save(actor("wrong_obs", wrong, ["Relu"], 100, md), "wrong_obs.onnx")

    # wrong_order: the first two joints swapped in the metadata.
    order = md["marta.joint_order"].split(",")
    order[0], order[1] = order[1], order[0]
    save(actor("wrong_order", hold, ["Relu"], n_obs, {**md, "marta.joint_order": ",".join(order)}), "wrong_order.onnx")

    # wrong_limits: LeftKneePitch's upper limit 60 deg instead of the robot's.
    limits = md["marta.joint_limits_rad"].split(",")
    lo = limits[3].split(":")[0]
    limits[3] = f"{lo}:{np.radians(60.0):.6f}"
    save(actor("wrong_limits", hold, ["Relu"], n_obs, {**md, "marta.joint_limits_rad": ",".join(limits)}), "wrong_limits.onnx")

    # corrupt: the first 300 bytes of hold.onnx.
    data = (args.out / "hold.onnx").read_bytes()
    (args.out / "corrupt.onnx").write_bytes(data[:300])
    print(args.out / "corrupt.onnx")

    # ---- issue 14: files each command must refuse, or a NaN the runtime must catch ----
    knee = md["marta.joint_order"].split(",").index("LeftKneePitch")

    def with_start(value):
        pose = md["marta.start_pose_rad"].split(",")
        pose[knee] = value
        return {**md, "marta.start_pose_rad": ",".join(pose)}

    # start_*: hold, with LeftKneePitch's start pose out of its limits, +inf, NaN.
    for name, value in [("start_knee_10rad", "10.000000"), ("start_inf", "inf"), ("start_nan", "NaN")]:
        save(actor(name, hold, ["Relu"], n_obs, with_start(value)), f"{name}.onnx")

    # dup_key: hold, with a second, different marta.start_pose_rad.
    m = actor("dup_key", hold, ["Relu"], n_obs, md)
    m.metadata_props.append(onnx.StringStringEntryProto(key="marta.start_pose_rad", value=with_start("0.5")["marta.start_pose_rad"]))
    save(m, "dup_key.onnx")

    # dangling_output: the graph output "action" is produced by no node (tract-onnx panicked).
    m = actor("dangling_output", hold, ["Relu"], n_obs, md)
    m.graph.node[-1].output[0] = "not_the_action"
    save(m, "dangling_output.onnx")

    # int64_input: the observation input declared int64 (tract ran it as f32 anyway).
    m = actor("int64_input", hold, ["Relu"], n_obs, md)
    m.graph.input[0].type.tensor_type.elem_type = TensorProto.INT64
    save(m, "int64_input.onnx")

    # nan_on_robot(_tract): hold plus (d / d - 1) on every joint, d = ball_offset.x - 0.30:
    # 0 for the random observations of the load-time checks, NaN (0 / 0) on the robot,
    # whose ball offset input is the task's 0.30 m. The _tract one has a LeakyRelu, so it
    # runs on tract, whose Tanh kernel turns NaN into -1. nan_always(_tract): the same with
    # d = ball_offset.x - ball_offset.x, NaN for every observation, from finite weights.
    ball = [f["name"] for f in c["obs_layout"]].index("ball_offset")
    ball_at = sum(f["size"] for f in c["obs_layout"][:ball])
    for name, act in [("nan_on_robot", "Relu"), ("nan_on_robot_tract", "LeakyRelu"),
                      ("nan_always", "Relu"), ("nan_always_tract", "LeakyRelu")]:
        m = actor(name, hold, [act], n_obs, md, final=None)
        g = m.graph
        last = g.node[-1]  # Identity(h1) -> action
        g.node.remove(last)
        g.initializer.extend([
            numpy_helper.from_array(np.array([ball_at], dtype=np.int64), "ball_idx"),
            numpy_helper.from_array(np.array(0.30, dtype=np.float32), "ball_x"),
            numpy_helper.from_array(np.array(1.0, dtype=np.float32), "one"),
        ])
        g.node.extend([
            helper.make_node("Gather", ["obs", "ball_idx"], ["bx"], axis=1),
            helper.make_node("Sub", ["bx", "bx" if name.startswith("nan_always") else "ball_x"], ["d"]),
            helper.make_node("Div", ["d", "d"], ["dd"]),
            helper.make_node("Sub", ["dd", "one"], ["zero_or_nan"]),
            helper.make_node("Add", [last.input[0], "zero_or_nan"], ["pre"]),
            helper.make_node("Tanh", ["pre"], ["action"]),
        ])
        onnx.checker.check_model(m)
        save(m, f"{name}.onnx")


if __name__ == "__main__":
    main()
