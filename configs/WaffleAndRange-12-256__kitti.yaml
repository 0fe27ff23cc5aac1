# WaffleAndRange L12 F256 (the reduced model), SemanticKITTI (19 classes).
# Source: Bender97/WaffleAndRange configs/WaffleIron-48-256__kitti.yaml (commit f8ccc67), copied
# verbatim except depth: that file says 4 (the released value); the reduced model has depth 12.
# drop stays 0.2 as in that file (SPEC states p = 0.2 only for the 48-layer models).
# dim_proj: 3/2/1 = project along z/y/x, 0 = range image (SPEC 4). fov_xyz rows carry a 4th value
# that nothing uses.
# Optional extension (ours, not in the authors' files): the range image used to compute range
# cells can be stated explicitly, e.g.
#   waffleiron:
#     range_image: {height: 64, width: 1024, fov_up: 3.0, fov_down: -25.0}
# Files without it (like this one) get the released code's values: height 32, width 1024,
# fov_up +10 deg, fov_down -30 deg, whatever the dataset -- what existing checkpoints were trained
# with. The range grid below (64 x 1024) is the range layer's grid shape, which is separate.
waffleiron: # Architecture of the backbone
  nb_channels: 256  # Define F = the feature size = width of the WaffleIron
  depth: 12         # Define L = the depth on the network
  fov_xyz:          # Define the FOV in meters
    - - -50 # min value on x-axis: -50 m
      - -50 # min value on y-axis: -50 m
      - -3  # min value on z-axis: -5 m
      - 100000
    - - 50  # max value on x-axis: 50 m
      - 50  # max value on y-axis: 50 m
      - 2   # max value on z-axis: 5 m
      - 1000000
  dim_proj:         # Define the sequence of projection (which is then repeated sequentially until \ell = L)
    - 3  # Project along the z axis at \ell = 1 (and then the same at all layer)
    - 2  # At \ell = 2, project along y
    - 1  # At \ell = 1, project along x
    - 0
  grids_size:       # Define here the size of the 2D grids
    - [250, 250]
    - [250,  12]
    - [250,  12]
    - [64, 1024]
  drop: 0.2

classif: # Architecture of the classifcation layer, after WaffleIron
  nb_class: 19      # Number of classes on nuscenes (after removing the ignore class)

embedding: # Architecture of the embedding layer, before WaffleIron
  input_feat:       # List of features on each point
    - "intensity"
    - "xyz"
    - "radius"
  size_input: 5     # Input feature size on each point
  neighbors: 16     # Neighborhood for embedding layer
  voxel_size: 0.1   # Voxel size for downsampling point cloud in pre-processing

dataloader:
  batch_size: 1
  num_workers: 5
  max_points: 20000

augmentations:
  rotation:
    - [2, 6]
  flip_xy: null
  scale:
    - [4, 5, 6, 7]
    - 0.1
  instance_cutmix: False # Will apply Cutmix *and* Polarmix

loss:
  lovasz: 1.0

optim:
  lr: .002
  weight_decay: 0.003

scheduler:
  min_lr: 0.00001
  max_epoch: 45
  epoch_warmup: 4
