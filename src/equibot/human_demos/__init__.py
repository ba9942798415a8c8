"""Human demonstration videos -> training data (paper appendix "Human Demo Parsing Infrastructure").

RGB-D recordings of a hand (:mod:`.recording`) go through perception (:mod:`.perception`: object
masks, hand keypoints), a robust alignment of the hand detector's frame onto the depth
(:mod:`.alignment`), hand -> end-effector extraction (:mod:`.hand_to_eef`), resampling to the
task's control rate with velocity actions (:mod:`.resample`) and into an episode store
(:mod:`.pipeline`). :mod:`.synthetic` films a kinematic hand performing a scripted demonstration
in simulation; :mod:`.visualize` draws a recording's check picture. Guide: ``docs/human-demos.md``.
"""

from .alignment import AlignmentConfig, SimilarityFit, robust_similarity, umeyama
from .hand_to_eef import GripperConfig, eef_frame, gripper_command, gripper_opening
from .pipeline import ProcessConfig, process_recording, process_recordings
from .recording import (
    FrameSizeError,
    HandKeypointsError,
    InvalidDepthError,
    MaskError,
    MetadataError,
    MissingFramesError,
    Recording,
    RecordingError,
    TimestampError,
    write_recording,
)

__all__ = [
    "AlignmentConfig", "SimilarityFit", "robust_similarity", "umeyama",
    "GripperConfig", "eef_frame", "gripper_command", "gripper_opening",
    "ProcessConfig", "process_recording", "process_recordings",
    "Recording", "RecordingError", "MetadataError", "MissingFramesError", "FrameSizeError", "TimestampError",
    "InvalidDepthError", "MaskError", "HandKeypointsError", "write_recording",
]
