//! evsbox-vision: camera models, geometry, features, matching, PnP and pose fusion.
//!
//! Owns: the math of every stage. Never: I/O beyond loading a model, runtime library or
//! calibration directory it is handed a path to, IPC, or global state other than the one ONNX Runtime environment.
//!
//! This release holds the camera model, calibration files and pose types every stage shares,
//! local features and matching (ORB through OpenCV, XFeat and the LighterGlue matcher through ONNX Runtime),
//! triangulation, the depth of moving objects (`depth`), the ONNX Runtime loader, and the
//! OpenCV binding check; PnP and fusion follow in their issues.
#![warn(missing_docs)]

pub mod apriltag;
pub mod backend;
pub mod calibration;
pub mod camera;
pub mod chessboard;
pub mod colmap_camera;
pub mod depth;
pub mod extrinsics;
pub mod features;
pub mod fusion;
pub mod holder;
pub mod image_codec;
pub mod lighterglue;
pub mod object_crop;
pub mod onnx_runtime;
pub mod opencv_backend;
pub mod pnp;
pub mod pose;
pub mod sift;
pub mod stats;
pub mod triangulation;
pub mod undistort;
pub mod view_warp;
pub mod xfeat;
