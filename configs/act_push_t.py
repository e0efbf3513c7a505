r"""ACT on oracle push-T demonstrations, 64×64, for a ~5-minute H100 run.

    python -m wpjax.baselines.demos --num 100 --seed 200 --out data/push_t_demos
    python train/act.py --config configs/act_push_t.py --data data/push_t_demos \
        --out runs/act_push_t
    python eval/baselines_push_t.py --policy act=runs/act_push_t \
        --policy act_ensemble=runs/act_push_t --out eval/results/baselines_push_t.json --merge

Model (``wpjax.baselines.act``): a CVAE with a 32-d latent and KL weight 10 (ACT's); chunks of
16 actions (2.9 s at dt 0.18 s, Diffusion Policy's prediction horizon; ACT's 100 would be 18 s
of a 54-s episode), 8 executed per query (``act``) or temporal ensembling over the last 16
queries with ACT's weights ``exp(0.01 · age)`` (``act_ensemble``); one observed frame (ACT's
single image). Backbone: Diffusion Policy's ResNet-18 layout with group norm from scratch
(64-128-256-512, 11.2M parameters), so the two baselines differ in the action head only; its
4×4 map at 64 px gives 16 tokens. Transformer width 256, 8 heads, MLP 1024, 4 encoder layers,
1 decoder layer, 4 CVAE-encoder layers: 7.5M parameters, 18.7M in all. ACT's width 512 and MLP
3200 (here ``model.net.width=512 model.net.mlp_ratio=6``: 50.4M in all) is sized for hours of
training on 50 demonstrations of 14-DoF arms at 480×640; with ~100 demonstrations at 64×64, no
dropout and a few minutes, the narrower transformer is the documented choice.

Training: the recipe of ``diffusion_policy_push_t.py`` where ACT's would not fit a few minutes
(ACT: AdamW lr 1e-5, batch 8, wd 1e-4, thousands of epochs): batch 256 windows, AdamW lr 1e-4
(a transformer; Diffusion Policy's U-Net takes 3e-4) with 500 warm-up steps and a cosine decay,
weight decay 1e-2, clip 1.0, a weight average with decay up to 0.999 (exported; ACT has none),
±4 px random shifts. ``train.max_minutes=4`` stops training, evaluates, checkpoints and exports
within a 5-minute slot whatever ``train.steps`` is (a ceiling that also sets the cosine
schedule's length: set it near the measured ``steps_per_s`` × 200 s).

Export: every 1000 steps the weight average runs 50 closed-loop push-T episodes on the simulator
from validation starts (seed 300: neither the evaluation's 100 nor the demonstrations' 200), and
the step with the lowest ``val_failure`` is exported (``train.keep_best``), not the last one.
"""

from wpjax.baselines.act import ACTConfig, ACTNetConfig, ACTTrainConfig
from wpjax.baselines.diffusion_policy import ClosedLoopValConfig, DPDataConfig
from wpjax.train_loop import LoopConfig, OptimConfig

CONFIG = ACTTrainConfig(
    model=ACTConfig(
        net=ACTNetConfig(
            frame_channels=3,
            action_dim=2,
            obs_horizon=1,
            chunk=16,
            encoder_widths=(64, 128, 256, 512),
            encoder_blocks=2,
            stem_stride=2,
            width=256,
            heads=8,
            mlp_ratio=4,
            encoder_layers=4,
            decoder_layers=1,
            cvae_layers=4,
            latent_dim=32,
            dtype="float32",
        ),
        action_limit=0.2,
        kl_weight=10.0,
        shift_pixels=4,
        exec_horizon=8,
        ensemble_window=16,
        ensemble_decay=0.01,
    ),
    data=DPDataConfig(resolution=64, held_out_fraction=0.1, split_seed=0),
    optim=OptimConfig(
        lr=1e-4,
        weight_decay=1e-2,
        eps=1e-8,
        warmup_steps=500,
        schedule="cosine",
        final_lr_fraction=0.05,
        grad_clip=1.0,
    ),
    train=LoopConfig(
        steps=10_000,
        batch_size=256,
        seed=0,
        log_every=100,
        eval_every=1000,
        eval_batches=4,
        sample_every=0,
        checkpoint_every=2500,
        keep_checkpoints=2,
        max_minutes=4.0,
        keep_best="val_failure",
    ),
    ema_decay=0.999,
    val=ClosedLoopValConfig(starts=50, steps=300, seed=300),
)
