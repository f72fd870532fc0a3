"""ndfjax: Neural Descriptor Fields for few-shot category-level pick-and-place, in JAX.

Pure array math: SE(3), Vector Neuron layers, the VN occupancy network, point and pose descriptor
fields, optimisers as values (Adam by default), multi-start pose optimisation, training,
procedural shape categories and the ray-cast data pipeline. Nothing here imports MuJoCo; the
simulated world lives in `envs`.

Typical use::

    import ndfjax
    net_cfg, params = ndfjax.load_pretrained()
    latent = ndfjax.encode(params, net_cfg, cloud_world)           # (N, 3) -> Latent
    desc = ndfjax.point_descriptor_batch(params, net_cfg, latent, pts_world)  # (Q, 2049)
"""

from ndfjax import (
    adam,
    cameras,
    checkpoint,
    data,
    don,
    fields,
    fused_energy,
    occnet,
    optim,
    pointnet,
    policy,
    pose_opt,
    pretrained,
    raycast,
    registration,
    se3,
    shapes,
    torch_ckpt,
    train,
    validate,
    vn,
)
from ndfjax.fields import (
    batched_pose_energy,
    point_descriptor_field,
    pose_descriptor,
    pose_energy,
    target_descriptor,
)
from ndfjax.fused_energy import EnergyConfig
from ndfjax.occnet import (
    Latent,
    OccNetConfig,
    descriptor_dim,
    encode,
    occupancy,
    occupancy_batch,
    point_descriptor,
    point_descriptor_batch,
)
from ndfjax.optim import Optimizer
from ndfjax.pose_opt import PoseOptConfig, PoseOptResult, optimize_poses
from ndfjax.pretrained import load_pretrained
from ndfjax.shapes import CATEGORIES, ShapeParams, sample_params, split_seeds
from ndfjax.torch_ckpt import load_torch_checkpoint

__version__ = "0.1.0"
