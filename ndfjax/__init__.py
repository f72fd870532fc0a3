"""ndfjax: Neural Descriptor Fields for few-shot category-level pick-and-place, in JAX.

Pure array math: SE(3), Vector Neuron layers, the VN occupancy network, point and pose descriptor
fields, Adam, multi-start pose optimisation, training, procedural shape categories and the
ray-cast data pipeline. Nothing here imports MuJoCo; the simulated world lives in `envs`.

Typical use::

    import ndfjax
    net_cfg, params = ndfjax.load_pretrained()
    latent = ndfjax.encode(params, net_cfg, cloud_world)           # (N, 3) -> Latent
    desc = ndfjax.point_descriptor_batch(params, net_cfg, latent, pts_world)  # (Q, 2049)
"""

from ndfjax import adam
from ndfjax import cameras
from ndfjax import data
from ndfjax import fields
from ndfjax import occnet
from ndfjax import policy
from ndfjax import pose_opt
from ndfjax import pretrained
from ndfjax import raycast
from ndfjax import se3
from ndfjax import shapes
from ndfjax import train
from ndfjax import vn
from ndfjax.fields import batched_pose_energy
from ndfjax.fields import point_descriptor_field
from ndfjax.fields import pose_descriptor
from ndfjax.fields import pose_energy
from ndfjax.fields import target_descriptor
from ndfjax.occnet import Latent
from ndfjax.occnet import OccNetConfig
from ndfjax.occnet import descriptor_dim
from ndfjax.occnet import encode
from ndfjax.occnet import occupancy
from ndfjax.occnet import occupancy_batch
from ndfjax.occnet import point_descriptor
from ndfjax.occnet import point_descriptor_batch
from ndfjax.pose_opt import PoseOptConfig
from ndfjax.pose_opt import PoseOptResult
from ndfjax.pose_opt import optimize_poses
from ndfjax.pretrained import load_pretrained
from ndfjax.shapes import CATEGORIES
from ndfjax.shapes import ShapeParams
from ndfjax.shapes import sample_params
from ndfjax.shapes import split_seeds

__version__ = "0.1.0"
