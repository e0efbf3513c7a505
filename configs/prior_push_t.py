r"""Play action prior on push-T play data, 64×64, for a ~5-minute run on one H100.

    python -m wpjax.data.generate --scene push_t --hours 4 --resolution 64 --out data/push_t_play
    python train/prior.py --config configs/prior_push_t.py \
        --data data/push_t_play --out runs/prior_push_t
    python eval/prior_play.py --run runs/prior_push_t --out eval/results/prior_push_t.json

Model: the last 2 frames (Diffusion Policy's observation horizon) and the last action in,
chunks of T_chunk = 8 actions (1.44 s) out. Observation: a conv encoder (levels [32, 64, 128,
128], stride 2, to a 4×4 map, flattened) + the pusher's and the T's colour-key moments read off
each frame + the last action; a 1-D temporal denoiser of 3 res blocks × 256 channels, kernel 5,
with FiLM (adaptive group norm); auxiliary chunk regression from the observation (weight 1).
EDM with Heun 5 steps (9 network calls) from σ_max·N(0, I) on σ 2 → 0.05, no offset noise
(``wpjax.prior.PRIOR_EDM``). About 3.7M parameters; 0.11 GFLOP per training example (forward),
0.3 GFLOP per sampled chunk (9 calls), the encoder run once per state.

Against over-fitting (the first 3-minute run's held-out loss rose from 0.58 at step 2,000 to
1.12 at 11,466 while its training loss fell to 0.22): the context frames of each training window
are shifted by up to 4 pixels (``model.shift_pixels``, Diffusion Policy's random crop), the
held-out loss is evaluated every 1,000 steps and the parameters with the lowest one are exported
(``train.keep_best``).

Budget: ``train.max_minutes=4`` stops training, evaluates, checkpoints and exports within a
5-minute slot (start-up and compilation included), whatever ``train.steps`` is (a ceiling that
also sets the cosine schedule's length). Batch 256 windows (the world model is trained on 128);
AdamW lr 3e-4 with 200 warm-up steps and a cosine decay, weight decay 1e-2, clip 1.0.
"""

from wpjax.prior import PriorConfig, PriorDataConfig, PriorNetConfig, PriorTrainConfig
from wpjax.train_loop import LoopConfig, OptimConfig

CONFIG = PriorTrainConfig(
    model=PriorConfig(
        net=PriorNetConfig(
            frame_channels=3,
            action_dim=2,
            history=2,
            action_history=1,
            chunk=8,
            encoder_channels=(32, 64, 128, 128),
            pool=4,
            width=256,
            blocks=3,
            kernel=5,
            cond_dim=256,
            dtype="float32",
        ),
        action_limit=0.2,
        aux_weight=1.0,
        shift_pixels=4,
    ),
    data=PriorDataConfig(resolution=64, held_out_fraction=0.1, split_seed=0),
    optim=OptimConfig(
        lr=3e-4,
        weight_decay=1e-2,
        eps=1e-8,
        warmup_steps=200,
        schedule="cosine",
        final_lr_fraction=0.05,
        grad_clip=1.0,
    ),
    train=LoopConfig(
        steps=20_000,
        batch_size=256,
        seed=0,
        log_every=100,
        eval_every=1000,
        eval_batches=8,
        sample_every=0,
        checkpoint_every=5000,
        keep_checkpoints=2,
        max_minutes=4.0,
        keep_best="held_out_loss",
    ),
)
