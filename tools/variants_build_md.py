"""Write copper_probe/assets/variants/BUILD.md from the shipped variants' training records.

Usage: python tools/variants_build_md.py BUILD_DIR [--speeds NOTE]   (run by tools/train_variants.sh after copying the variants;
BUILD_DIR is where the runs' ``speed.json`` files lie, for the steps/s column: without every one of them the
file is not written, so that a run elsewhere cannot blank the column; NOTE, how the runs shared the machine, is
appended to the table's note on speeds)
"""

from __future__ import annotations

import json
import sys
from dataclasses import fields
from pathlib import Path

from copper_probe.data.sim.scene import BLUE_SIZE_DEFAULT
from copper_probe.models.config import PolicyConfig
from copper_probe.training.trainer import TrainConfig

ROOT = Path(__file__).resolve().parents[1] / "copper_probe" / "assets" / "variants"
VARIANTS = ("full", "no_future", "no_vision", "no_future_no_vision", "no_world", "state_only")


# Training flags that differ from the defaults are part of the recipe's command (name in train_config, flag).
RECIPE_FLAGS = (("world_pool", "--world-pool"), ("augment_shift", "--augment-shift"), ("state_dropout", "--state-dropout"),
                ("early_frames", "--early-frames"), ("early_weight", "--early-weight"), ("weights_ema", "--weights-ema"),
                ("relative_actions", "--relative-actions"), ("future_weight", "--future-weight"))


# steps/s come from each run's own timing, so they say how fast the run went where it ran, not how fast it can go.
SPEED_NOTE = ("steps/s: each run's `speed.json` (the steps it trained in one go, from a resume on, over their wall time), "
              "measured wherever and beside whatever the run trained")


def _flag_value(value: object) -> str:
    if isinstance(value, (list, tuple)):
        return ",".join(str(v) for v in value)
    return f"{value:g}"


def recipe_flags(tc: dict) -> str:
    """`` --flag value`` for every recipe setting of ``tc`` that is not the trainer's default."""
    defaults = {f.name: f.default for f in fields(TrainConfig)}
    return "".join(f" {flag} {_flag_value(tc[name])}" for name, flag in RECIPE_FLAGS
                   if name in tc and _flag_value(tc[name]) != _flag_value(defaults[name]))  # fmt: skip


def world_source(tc: dict) -> str:
    pos = tc["world_position_dims"]
    if tc.get("world_pool"):
        px = tc["world_pool"]
        return (f"16×16 patches, ImageNet-normalised, each as the means of its {px}×{px} pixel cells "
                f"({tc['world_dim'] - pos} channels: `--world-pool {px}`, which keeps where things lie inside the patch)")
    return f"16×16 patches, ImageNet-normalised, a fixed orthogonal projection to {tc['world_dim'] - pos} dims (seed 0)"


def main() -> None:
    args = sys.argv[1:]
    note = ""
    if len(args) == 3 and args[1] == "--speeds":
        note, args = f"; {args[2]}", args[:1]
    if len(args) != 1:
        raise SystemExit("usage: python tools/variants_build_md.py BUILD_DIR [--speeds 'how the runs shared the machine'] "
                         "(BUILD_DIR: the folder of the runs' speed.json files)")
    build = Path(args[0])
    missing = [v for v in VARIANTS if (ROOT / v / "training.json").is_file() and not (build / v / "speed.json").is_file()]
    if missing:
        raise SystemExit(f"{build} lacks speed.json for {', '.join(missing)}; give the folder the runs trained in")
    full = json.loads((ROOT / "full" / "training.json").read_text())
    tc = full["train_config"]
    cfg = PolicyConfig.from_dict(json.loads((ROOT / "full" / "config.json").read_text())["config"])
    recipe = full["dataset"]["recipe"]
    sim = recipe["simulate"]
    views = ", ".join(f"{v.key.removeprefix('observation.images.')} {v.height}x{v.width}" for v in cfg.views)
    rows = []
    for v in VARIANTS:
        if not (ROOT / v / "training.json").is_file():
            continue
        t = json.loads((ROOT / v / "training.json").read_text())
        first, last = t["log"][0], t["log"][-1]
        pred = f"{first['prediction']:.3f} → {last['prediction']:.3f}" if "prediction" in last else "—"
        speed = f"{json.loads((build / v / 'speed.json').read_text())['steps_per_second']:.2f}"
        size = sum(f.stat().st_size for f in (ROOT / v).iterdir()) / 1e6
        rows.append(f"| `{v}` | {t['parameters']:,} | {size:.1f} MB | {t['steps_done']} | {speed} | "
                    f"{first['action']:.3f} → {last['action']:.3f} | {pred} |")
    text = f"""# The shipped variants

Five small Copper-Policy variants, named as the paper's figure script names them
(`full`, `no_future`, `no_vision`, `no_future_no_vision`) plus `no_world` (no world
input and no future expert), and a reference that sees no image (`state_only`: the
`no_world` model fed blank views in training and in closed loop, so only the state and
the instruction reach it), each trained by `copper-probe train` with one recipe on one
simulated dataset. Each folder holds a toolkit checkpoint (`config.json` +
`model.safetensors`), the frozen word-table instruction embeddings
(`text_embeddings.safetensors`) and the run's record (`training.json`: every setting,
the training dataset's recipe and content fingerprint, the held-out episodes with the
SHA-256 of their content, the loss log). No file names a path of the machine that built
them. `evaluation.json` is the closed-loop study of all six
(`python tools/closed_loop_study.py WORK_DIR`).

## How they were made

```bash
tools/train_variants.sh build/     # runs the commands below (resumable), then copies the files here
python tools/closed_loop_study.py build/study --replicate-seed 1 --train-ds build/train_ds
```

1. Dataset ({len(sim['tasks'])} tasks × {sim['episodes_per_task']} expert episodes of {sim['frames']} frames, scene base seed
   **{sim['seed']}**, cameras {views}):

   `{recipe['command']}`

   `--action-noise {sim['action_noise']:g}` injects noise into the demonstrator (DART): every 8 frames the arm's executed
   target is offset by a draw (zero with probability 1/2, else sd {100 * sim['action_noise']:g} cm in x and y, half in z)
   while the recorded action stays the expert's command, so the data show how to return to the task from states a
   policy's own errors lead to. PNG storage keeps the frames bit-identical to what the closed loop renders.
2. Each variant: `copper-probe train train_ds --out VARIANT --variant VARIANT --steps {tc['steps']} --seed {tc['seed']} --threads 1{recipe_flags(tc)}`
   (the state-only reference: `--steps 2000`; it sees no image, so more steps cannot give it vision)
   (batch {tc['batch_size']}, AdamW lr {tc['lr']:g} with {tc['warmup']} warm-up steps and cosine decay to {tc['lr_floor']:g}×,
   weight decay {tc['weight_decay']:g}, gradient clip {tc['grad_clip']:g}, EMA decay {tc['ema_decay']:g}, prediction weight
   {tc['future_weight']:g}, noise levels u ~ shift-{tc['time_shift']:g} uniform; {tc['holdout_per_task']} episodes per task held out;
   {full['frames']} training frames). Model: the `tiny-robotwin` structure sized from the dataset: K = {cfg.num_queries} compact
   tokens of width d = {cfg.compact_dim} (random overlap at rank 8: 8/{cfg.compact_dim} = {8 / cfg.compact_dim:.3f} in the channel
   space), |v_t| = {cfg.num_current_tokens} sampler tokens of width {cfg.hidden_dim}, MoT {cfg.num_layers} layers × {cfg.num_heads}
   heads, compactor comparator width {cfg.compact_comparator_dim}, DINO width {cfg.dino.hidden_size}, horizon {cfg.action_horizon},
   N_f = {cfg.num_future_steps}. World source = pixels: {world_source(tc)}
   and {tc['world_position_dims']} channels of a fixed 2-D sin-cos
   code of the patch's place in its view (a pretrained ViT's tokens carry where they are; raw patches do not, and the
   compactor adds no position of its own). Text = frozen word table (seed {tc['text_seed']}). torch {full['torch_version']},
   1 thread per run. `--state-dropout {tc.get('state_dropout', 0):g}` shows that share of training samples the dataset's
   mean state instead of their own, so the policy must find the arm and the objects in the images;
   `--hold-world` (the same numbers, ~1.6× the steps/s, ~14 GB at 400 episodes per task) keeps the pooled pixel tokens in
   memory, mapped with the decoded views from `WORK/cache` (`--feature-cache`), so `LANES=2` trains two runs at once on a
   24 GB machine, sharing one copy (`LANES=1`, one at a time, is the script's default).
3. `copper-probe evaluate VARIANT --rollouts 10 --perturbations` for all six, surgery in the loop on `full`, and
   `copper-probe evaluate VARIANT --closed-loop-only --rollouts 50` for the clean rates with narrower intervals,
   and each trained variant trained again with `--seed 1` (the same recipe otherwise, checked against its
   `training.json`) and evaluated the same way, for the spread between two runs of one recipe
   (`tools/closed_loop_study.py` lists every command).

Why the world changed for these variants: object yaws are drawn in ±30° (they were ±45°: a cube looks the same every
quarter turn, so the old range put the grasp yaw's wrap point inside the distribution, two near-identical images asking
for grasps 90° apart); the cameras are larger (cam_high 112×128, the two others 48×64) so that K ≥ 16. The tasks still
depend on where the objects are (positions uniform over 26 × 20 cm).""" + (
        f" The blue block's base is {100 * sim['blue_size']:g} cm wide (`--blue-size {sim['blue_size']:g}`; the cube's is 4 cm), so "
        "that stacking forgives a red block set down off the centre as the other tasks forgive their goals "
        "(README, `simulate --blue-size`)." if sim.get("blue_size", BLUE_SIZE_DEFAULT) != BLUE_SIZE_DEFAULT else "") + (
        " The arm starts behind the objects' area (`--arm-start behind`: y 17–22 cm, at least 7 cm from every object), "
        "so every episode begins with an approach the cameras follow, where before some objects started right below "
        "the tool, out of the wrist camera's view." if sim.get("arm_start", "over") != "over" else "") + (
        " The push task draws the red block's start footprint on the table (`--push-mark`): its goal is a 7 cm "
        "displacement from the start, which a policy that sees one frame cannot judge without it." if sim.get("push_mark") else "") + (
        f" Each finger pad is {100 * sim.get('finger_width', 0.024):g} cm wide across the closing direction "
        f"(`--finger-width {sim.get('finger_width', 0.024):g}`; 2.4 cm by default), so a grasp that closes up to "
        "about that far off the object's centre still holds it." if sim.get("finger_width", 0.024) != 0.024 else "") + """

| variant | trainable parameters | files | steps | steps/s (1 thread) | action loss (first → last log window) | prediction loss |
|---|---|---|---|---|---|---|
""" + "\n".join(rows) + "\n\n" + SPEED_NOTE + note + ".\n"
    (ROOT / "BUILD.md").write_text(text, encoding="utf-8")
    print(f"wrote {ROOT / 'BUILD.md'}")


if __name__ == "__main__":
    main()
