# avatarkit preprocess input=DIR out=DIR: frames, masks and cameras in the `colmap` layout.
input: ???                 # folder of per-camera videos (cam00.mp4) or image folders (cam00/); or one video
out: ???                   # capture folder to write (must be new or empty unless overwrite=true)
masks: null                # user masks laid out like input (folder or video per camera)
background: null           # background plates: <camera>.png | <camera>.mp4 | <camera>/ ; masks by subtraction
cameras: null              # known calibration: COLMAP model folder or .npz (names, K, w2c, dist); null: pycolmap
calibration_images: null   # one picture per camera to calibrate on (<camera>.png); null: calibration_frame
calibration_frame: 0
camera_model: SIMPLE_RADIAL   # COLMAP model fitted per camera; its distortion is removed from the frames
single_camera: false       # one set of intrinsics for all cameras (identical cameras and lenses)
focal_factor: 1.2          # initial focal length / larger image side (COLMAP's default)
min_registered: null       # cameras that must register; null: all
rig_radius: 1.0            # metres from the cameras to the point they look at: fixes the scale
every: 1                   # keep every n-th frame
max_frames: null
resize: 1.0                # scale after undistortion (K scaled to match)
mask_threshold: 16         # MOG2 varThreshold (squared Mahalanobis distance)
overwrite: false
verbose: false             # pycolmap's own log
defaults:
  - _self_
  - override hydra/job_logging: disabled
hydra:
  run:
    dir: .
  output_subdir: null
