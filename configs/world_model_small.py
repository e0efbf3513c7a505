r"""A CPU-sized world model, 32×32: what a few tens of minutes on a 2-core CPU can train, for
trying the pipeline without a GPU (e.g. on ``eval/pusht_external.py`` data collected at 32 px).

    python eval/pusht_external.py collect --out data/gym_pusht_play32 --episodes 200 \
        --resolution 32
    python train/world_model.py --config configs/world_model_small.py \
        --data data/gym_pusht_play32 --out runs/wm_gym_pusht32

The push-T recipe (``world_model_push_t.py``) at half the resolution and a fraction of the
width: U-Net levels [32, 32, 64], 1 res block, 128-d condition, h = 4, float32 (bfloat16 is
slow on CPUs), no self-fed step; batch 32, AdamW lr 3e-4. ``train.max_minutes=40`` bounds the
run; ``steps`` is a ceiling.
"""

from wpjax.nn import DenoiserConfig
from wpjax.train_loop import LoopConfig, OptimConfig, WindowDataConfig, WorldModelTrainConfig
from wpjax.world_model import WorldModelConfig

CONFIG = WorldModelTrainConfig(
    model=WorldModelConfig(
        denoiser=DenoiserConfig(frame_channels=3, action_dim=2, history=4, levels=(32, 32, 64),
                                res_blocks=1, cond_dim=128, dtype="float32")
    ),
    data=WindowDataConfig(resolution=32, held_out_fraction=0.1, split_seed=0, self_fed_steps=0,
                          sample_steps=8),
    optim=OptimConfig(lr=3e-4, weight_decay=1e-2, eps=1e-8, warmup_steps=100,
                      schedule="constant", grad_clip=1.0),
    train=LoopConfig(steps=50_000, batch_size=32, seed=0, log_every=100, eval_every=1000,
                     eval_batches=4, sample_every=0, checkpoint_every=1000, keep_checkpoints=2,
                     max_minutes=40.0),
)
