"""Write copper_probe/assets/variants/BUILD.md from the shipped variants' training records.

Usage: python tools/variants_build_md.py   (run by tools/train_variants.sh after copying the variants)
"""

from __future__ import annotations

import json
from pathlib import Path

from copper_probe.models.config import PolicyConfig

ROOT = Path(__file__).resolve().parents[1] / "copper_probe" / "assets" / "variants"
VARIANTS = ("full", "no_future", "no_vision", "no_future_no_vision", "no_world")


def main() -> None:
    full = json.loads((ROOT / "full" / "training.json").read_text())
    tc = full["train_config"]
    cfg = PolicyConfig.from_dict(json.loads((ROOT / "full" / "config.json").read_text())["config"])
    rows = []
    for v in VARIANTS:
        t = json.loads((ROOT / v / "training.json").read_text())
        first, last = t["log"][0], t["log"][-1]
        pred = f"{first['prediction']:.3f} → {last['prediction']:.3f}" if "prediction" in last else "—"
        rows.append(f"| `{v}` | {t['parameters']:,} | {t['steps_done']} | {first['action']:.3f} → {last['action']:.3f} | {pred} |")
    text = f"""# The shipped variants

Five small Copper-Policy variants, named as the paper's figure script names them
(`full`, `no_future`, `no_vision`, `no_future_no_vision`) plus `no_world` (no world
input and no future expert), each trained by `copper-probe train` on one simulated
dataset. Each folder holds a toolkit checkpoint (`config.json` + `model.safetensors`),
the frozen word-table instruction embeddings (`text_embeddings.safetensors`) and the
run's record (`training.json`: settings, held-out episodes, loss log).
`evaluation.json` is `copper-probe evaluate` on all five.

## How they were made

```bash
STEPS={tc['steps']} tools/train_variants.sh build/     # runs the commands below, then copies the files here
```

1. Dataset: `copper-probe simulate train_ds --tasks push_red_left lift_cube stack_red_on_blue touch_green
   --episodes-per-task 20 --seed 7 --image-size cam_left_wrist=32x48 --image-size cam_right_wrist=32x48 --masks`
   (80 expert episodes of 64 frames, RoboTwin camera layout: cam_high 64x80, two 32x48 views; all 80 expert
   rollouts succeed; scene base seed **7**).
2. Each variant: `copper-probe train train_ds --out VARIANT --variant VARIANT --steps {tc['steps']} --seed {tc['seed']} --threads 1`
   (batch {tc['batch_size']}, AdamW lr {tc['lr']:g} with {tc['warmup']} warm-up steps and cosine decay to {tc['lr_floor']:g}×,
   weight decay {tc['weight_decay']:g}, gradient clip {tc['grad_clip']:g}, EMA decay {tc['ema_decay']:g}, prediction weight
   {tc['future_weight']:g}, noise levels u ~ shift-{tc['time_shift']:g} uniform; {tc['holdout_per_task']} episodes per task held out;
   {full['frames']} training frames). Model: the `tiny-robotwin` structure sized from the dataset (K = {cfg.num_queries} compact
   tokens of width {cfg.compact_dim}, |v_t| = {cfg.num_current_tokens} sampler tokens of width {cfg.hidden_dim}, MoT {cfg.num_layers} layers,
   horizon {cfg.action_horizon}, N_f = {cfg.num_future_steps}), world source = pixels (16×16 patches, ImageNet-normalised, fixed
   orthogonal projection to {tc['world_dim']} dims, seed 0), text = frozen word table (seed {tc['text_seed']}),
   torch {full['torch_version']}, 1 thread.
3. `copper-probe evaluate full no_future no_vision no_future_no_vision no_world --rollouts 10 --json evaluation.json`.

| variant | trainable parameters | steps | action loss (first → last log window) | prediction loss |
|---|---|---|---|---|
""" + "\n".join(rows) + "\n"
    (ROOT / "BUILD.md").write_text(text, encoding="utf-8")
    print(f"wrote {ROOT / 'BUILD.md'}")


if __name__ == "__main__":
    main()
