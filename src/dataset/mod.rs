//! Datasets of demonstrations: a folder of episode logs ([`logs`]: which files, what they
//! hold, what in them would mislead training) and LeRobot v3.0 datasets ([`lerobot`]: the
//! layout, reading, writing, statistics, and the conversion from and to episode logs).

pub mod lerobot;
pub mod logs;
