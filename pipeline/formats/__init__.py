"""The calibration files other tools read, one module per format family (docs/calibration-outputs.md):

    opencv      calibration.yaml (stereoCalibrate's K1 D1 K2 D2 R T, E, F, stereoRectify's R1 R2 P1 P2 Q) and the
                stereo_calib sample's intrinsics.yml / extrinsics.yml
    ros         left.yaml, right.yaml: camera_calibration / camera_info_manager's camera_info files
    kalibr      camchain.yaml: Kalibr's camera chain (pinhole, radtan)
    colmap      cameras.txt and rig_config.json: COLMAP's cameras and its rig configuration
    kitti       calib.txt (the object benchmark's P0..P3) and calib_cam_to_cam.txt (the raw recordings')
    cityscapes  camera.json: the rectified rig as a Cityscapes camera

Each writer takes a pipeline.calibration.Calibration and a path, writes through a temporary name and returns the
path; calibration.write_all calls them all.
"""
