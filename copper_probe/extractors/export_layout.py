"""What an extraction adds to the export directory format (README "Export directories").

Files::

    EXPORT/
      extraction.json        written first: the extraction's fingerprint; a rerun with
                             the same settings resumes, other settings are refused
      shards/shard-*.safetensors
      manifest.json          written last (its presence marks the export complete)

Shards hold whole episodes (``--episodes-per-shard``, default 1), so a shard is the
unit of resume and of rank sharding (shard i belongs to rank i mod N). Rows are the
recorded frames of each episode in frame order; ``perturbed.*`` rows are the sampled
frames under each perturbation, kind-major within a frame.

Representation keys (feature-file keys, read by every diagnostic):

========== ================= =====================================================
key        shape             what
========== ================= =====================================================
z          [n, K, d]         z_t (or, as the provenance's ``extraction.z`` says, the
                             EMA compactor's z~ or one read block's output)
v          [n, L, d_v]       grid-sampler tokens v_t
f          [n, N, C]         dense world-encoder tokens f(o_t) (``--reps ...,f``)
f_k        [n, K, C]         f averaged over each compact query's band (``f_k``)
action     [n, H, A]         the chunk a_{t:t+H-1}; past the episode end the last
                             action is repeated and ``extra.action_is_pad`` says so
episode    [n]               global id: dataset index * 1e6 + episode index
task       [n]               global id: dataset index * 1e6 + task index
========== ================= =====================================================

Extra keys (``extra.*``, ignored by the loader; row indices are shard-local; see
:data:`EXTRA_KEYS`).

Manifest ``provenance`` (PROTOCOL.md section 9 plus what a visualiser needs):
``checkpoint`` (path, content_hash, preset, variant, untrained, init_seed, step,
format), ``dataset`` (per dataset: path, info_sha256, fps, episodes_total and the
seeded ``selection``), ``extraction`` (the fingerprint: sampling, horizon,
perturbations with strengths and noise seed, reps, what z is, world encoder, text
source, dtype, device type, batch size, cameras, surgery, variant, and its hash
``fingerprint``), ``layout`` (views with key, size, patch grid, canvas origin and
patch offset; camera_keys in view order; world and DINO patch sizes, DINO image
sizes and grids; canvas; K, N, v_tokens; resize), ``episodes`` (per episode: id,
dataset, episode, task, instruction, length, number of frames, sampled frame ids),
``readings`` and ``toolkit``.
"""

from __future__ import annotations

# extra.<name> -> what it holds; every shard carries the same keys (maybe with 0 rows).
EXTRA_KEYS: dict[str, str] = {
    "action_is_pad": "[n, H] bool: True where the action chunk ran past the episode end",
    "coords": "[n, |v_t|, 2] (canvas) or [n, V, T, 2] (per view) sampler points, x = column, y = row in [-1, 1]",
    "attn_rows": "[R] int64: the clean rows (shard-local) whose attention is kept",
    "attn_z": "[R, H, K, N] float16: final read-block probabilities (rows sum to 1 over the query's band)",
    "mv": "[R, N] float32: m^V over the DINO patches of all views, softmax(cos / 0.1) averaged over v tokens",
}
