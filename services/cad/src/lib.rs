//! The rig's printed parts, generated from config so that what is printed is what the software
//! assumes: the body and its marker sheet (the landmark map's pads, the renderer's relief), the
//! carriage, the turntable and the light arm (`testbed cad` writes them).

pub mod body;
pub mod carriage;
pub mod gear;
pub mod light_arm;
pub mod solid;
pub mod turntable;
