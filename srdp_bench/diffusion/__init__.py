"""The diffusion core shared by every learned method (DP, SRDP, HIL, ACP).

* :mod:`.unet` — conditional 1-D conv U-Net with FiLM (``extra_cond`` slot for e.g. a stage embedding);
* :mod:`.scheduler` — DDPM schedule / noising and DDPM + DDIM steps (our own implementation; why and
  how it is checked against ``diffusers`` is in that module's docstring);
* :mod:`.sampler` — the reverse loop with ``guide`` (k > k_c) and ``project`` (k <= k_c) hooks;
* :mod:`.model` — :class:`DiffusionConfig` (horizons, schedule, the one network size) and
  :class:`DiffusionModel` (encoder + denoiser: ``loss``, ``sample``);
* :mod:`.encoder` — observation encoders (state; the registry where image encoders go);
* :mod:`.normalizer`, :mod:`.ema`, :mod:`.queue` (observation history, action queue);
* :mod:`.checkpoint` — checkpoint layout, atomic writes, checked loads, shipped paths;
* :mod:`.policy` — :class:`DiffusionPolicy`, the receding-horizon runtime the harness drives.
"""

from .checkpoint import default_checkpoint_path, load_checkpoint, save_checkpoint
from .ema import EMA
from .encoder import StateObsEncoder, build_obs_encoder, register_obs_encoder
from .model import DiffusionConfig, DiffusionModel
from .normalizer import MinMaxNormalizer
from .policy import DiffusionPolicy
from .queue import ActionQueue, ObsHistory
from .sampler import denoise
from .scheduler import NoiseScheduler
from .unet import ConditionalUnet1D

__all__ = ["ActionQueue", "ConditionalUnet1D", "DiffusionConfig", "DiffusionModel", "DiffusionPolicy", "EMA",
           "MinMaxNormalizer", "NoiseScheduler", "ObsHistory", "StateObsEncoder", "build_obs_encoder",
           "default_checkpoint_path", "denoise", "load_checkpoint", "register_obs_encoder", "save_checkpoint"]
