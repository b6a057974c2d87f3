//! reach-rec's library: the MCAP encodings of every stream, the camera's
//! images, the Foxglove scene, the recorder, and the replay reader (architecture.md, reach-rec).

pub mod camera;
pub mod encode;
pub mod live;
pub mod recorder;
pub mod replay;
pub mod scene;
