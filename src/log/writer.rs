//! The episode writer: JSON messages in zstd chunks, flushed often enough that a crash loses at
//! most about a second.

use super::{
    topics, ActionRecord, ChunkRecord, EpisodeMeta, FilmRecord, Label, ObservationRecord,
    SafetyEvent, TactilePairRecord, TimingRecord, METADATA_NAME,
};
use anyhow::{bail, Context, Result};
use base64::Engine as _;
use serde::Serialize;
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};
use std::fs::{File, OpenOptions};
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Close the chunk and flush at least this often (log time, and wall time).
pub(crate) const FLUSH_INTERVAL_NS: u64 = 1_000_000_000;
/// ... and whenever this much message data is waiting in the open chunk.
pub(crate) const FLUSH_BYTES: usize = 1 << 20;

/// One episode's MCAP log. Create it at the start of a rollout, call the record methods as the
/// loop runs, and [`finish`](Self::finish) at the end.
///
/// Dropping it without `finish` (an error path, a panic) still writes the footer, but does not
/// `fsync`. A `kill -9` leaves a file without a footer that [`super::read_episode`] reads.
///
/// Compression runs on the calling thread when a chunk closes (about once a second, a few ms for
/// a 1 MiB chunk); callers with a hard real-time loop should log from a separate thread.
pub struct EpisodeLog {
    path: PathBuf,
    w: mcap::Writer<BufWriter<File>>,
    /// topic -> (channel id, schema name)
    channels: HashMap<String, (u16, &'static str)>,
    sequence: HashMap<u16, u32>,
    joint_names: [String; 7],
    finger_names: [String; 2],
    /// Log time the current flush window started at; `None` until the first message.
    window_start_ns: Option<u64>,
    last_flush_wall: Instant,
    pending_bytes: usize,
}

/// Fails unless `path` can become a new episode log: it must not exist (a log is never
/// overwritten) and its folder must exist and take a new file. Commands check this before they
/// load a model or connect a robot, so a bad path costs nothing.
pub fn check_new_log_path(path: &Path) -> Result<()> {
    anyhow::ensure!(
        std::fs::symlink_metadata(path).is_err(),
        "episode log {} exists already (a log is never overwritten: give another --log)",
        path.display()
    );
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    anyhow::ensure!(
        dir.is_dir(),
        "episode log {}: the folder {} does not exist",
        path.display(),
        dir.display()
    );
    // Probe with the real name, then remove it: permissions, read-only mounts and name limits
    // all answer here.
    OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .with_context(|| format!("episode log {} cannot be created", path.display()))?;
    std::fs::remove_file(path)
        .with_context(|| format!("removing the probe of {}", path.display()))?;
    Ok(())
}

impl EpisodeLog {
    /// Creates the file (refusing to overwrite an existing one: each file is a rollout that
    /// cannot be re-run) and writes the metadata and the `/episode` message, flushed, so even an
    /// episode killed at once says what ran.
    pub fn create(path: &Path, meta: &EpisodeMeta) -> Result<Self> {
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)
            .with_context(|| format!("creating episode log {}", path.display()))?;
        let opts = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(FLUSH_BYTES as u64))
            .profile("")
            .library(concat!("tacfilm ", env!("CARGO_PKG_VERSION")))
            // Build each chunk in memory and write it whole. With seeking, the writer streams a
            // chunk into the file behind a placeholder header and patches the header at the end,
            // so a crash mid-chunk would leave a broken record in the middle of the tail.
            .disable_seeking(true);
        let w = opts
            .create(BufWriter::new(file))
            .with_context(|| format!("starting MCAP in {}", path.display()))?;
        // libfranka/franka_description name the joints `fr3_joint1..7` on an FR3 and
        // `panda_joint1..7` on a Panda/FER; matching them lets Foxglove drive a URDF.
        let prefix = if meta.robot.to_ascii_lowercase().contains("fr3") {
            "fr3"
        } else {
            "panda"
        };
        let mut log = EpisodeLog {
            path: path.to_path_buf(),
            w,
            channels: HashMap::new(),
            sequence: HashMap::new(),
            joint_names: std::array::from_fn(|i| format!("{prefix}_joint{}", i + 1)),
            finger_names: std::array::from_fn(|i| format!("{prefix}_finger_joint{}", i + 1)),
            window_start_ns: None,
            last_flush_wall: Instant::now(),
            pending_bytes: 0,
        };
        log.w.write_metadata(&mcap::records::Metadata {
            name: METADATA_NAME.to_string(),
            metadata: meta.to_metadata_map(),
        })?;
        log.json(
            topics::EPISODE,
            "tacfilm.EpisodeMeta",
            schema_meta,
            meta.started_unix_ns,
            meta,
        )?;
        log.flush()?;
        Ok(log)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A `foxglove.CompressedImage` on `topic`. `format` is `"jpeg"` or `"png"`; `data` is the
    /// encoded image (base64 in the JSON, as Foxglove's JSON schema declares).
    pub fn image(
        &mut self,
        topic: &str,
        t_ns: u64,
        frame_id: &str,
        format: &str,
        data: &[u8],
    ) -> Result<()> {
        self.image_seq(topic, t_ns, frame_id, format, data, None)
    }

    /// [`image`](Self::image) with the source's own sequence number, written as the message's
    /// `sequence` field (a sensor stream: `/tactile`).
    pub fn image_seq(
        &mut self,
        topic: &str,
        t_ns: u64,
        frame_id: &str,
        format: &str,
        data: &[u8],
        sequence: Option<u64>,
    ) -> Result<()> {
        if format != "jpeg" && format != "png" {
            bail!("image format {format:?} on {topic}: expected \"jpeg\" or \"png\"");
        }
        let id = self.channel(topic, "foxglove.CompressedImage", schema_compressed_image)?;
        // Built by hand: going through serde_json::Value would copy a large base64 string twice.
        let b64 = base64::engine::general_purpose::STANDARD.encode(data);
        let (sec, nsec) = split_ns(t_ns);
        let mut msg = String::with_capacity(b64.len() + 160);
        msg.push_str(&format!(
            "{{\"timestamp\":{{\"sec\":{sec},\"nsec\":{nsec}}},\"frame_id\":{},\"format\":{},",
            serde_json::to_string(frame_id)?,
            serde_json::to_string(format)?
        ));
        if let Some(n) = sequence {
            msg.push_str(&format!("\"sequence\":{n},"));
        }
        msg.push_str("\"data\":\"");
        msg.push_str(&b64);
        msg.push_str("\"}");
        self.write(id, t_ns, msg.as_bytes())
    }

    /// The robot state: `/observation` as recorded, plus the Foxglove views of it
    /// (`/joint_states`, `/ee_pose`) and `/wrench`.
    pub fn observation(&mut self, t_ns: u64, obs: &ObservationRecord) -> Result<()> {
        self.json(
            topics::OBSERVATION,
            "tacfilm.Observation",
            schema_observation,
            t_ns,
            obs,
        )?;

        let (sec, nsec) = split_ns(t_ns);
        let mut joints: Vec<Value> = (0..7)
            .map(|i| json!({"name": self.joint_names[i], "position": obs.q[i], "velocity": obs.dq[i]}))
            .collect();
        // Each finger moves half the opening.
        for name in &self.finger_names {
            joints.push(json!({"name": name, "position": obs.gripper_width / 2.0}));
        }
        let js = json!({"timestamp": {"sec": sec, "nsec": nsec}, "joints": joints});
        self.json(
            topics::JOINT_STATES,
            "foxglove.JointStates",
            schema_joint_states,
            t_ns,
            &js,
        )?;

        let m = &obs.ee_pose;
        let [qx, qy, qz, qw] = quaternion_from_o_t_ee(m);
        let pose = json!({
            "timestamp": {"sec": sec, "nsec": nsec},
            "frame_id": "base",
            "pose": {
                "position": {"x": m[12], "y": m[13], "z": m[14]},
                "orientation": {"x": qx, "y": qy, "z": qz, "w": qw},
            }
        });
        self.json(
            topics::EE_POSE,
            "foxglove.PoseInFrame",
            schema_pose_in_frame,
            t_ns,
            &pose,
        )?;

        let f = &obs.wrench;
        let wrench = json!({
            "force": [f[0], f[1], f[2]],
            "torque": [f[3], f[4], f[5]],
            "magnitude": obs.force_magnitude(),
        });
        self.json(
            topics::WRENCH,
            "tacfilm.Wrench",
            schema_wrench,
            t_ns,
            &wrench,
        )
    }

    pub fn action(&mut self, t_ns: u64, a: &ActionRecord) -> Result<()> {
        self.json(topics::ACTION, "tacfilm.Action", schema_action, t_ns, a)
    }

    pub fn chunk(&mut self, t_ns: u64, c: &ChunkRecord) -> Result<()> {
        self.json(topics::CHUNK, "tacfilm.Chunk", schema_chunk, t_ns, c)
    }

    pub fn film(&mut self, t_ns: u64, f: &FilmRecord) -> Result<()> {
        self.json(topics::FILM, "tacfilm.Film", schema_film, t_ns, f)
    }

    /// The tactile frames (by sequence number) the policy was given at one step.
    pub fn tactile_pair(&mut self, t_ns: u64, p: &TactilePairRecord) -> Result<()> {
        self.json(
            topics::TACTILE_PAIR,
            "tacfilm.TactilePair",
            schema_tactile_pair,
            t_ns,
            p,
        )
    }

    pub fn timing(&mut self, t_ns: u64, t: &TimingRecord) -> Result<()> {
        self.json(topics::TIMING, "tacfilm.Timing", schema_timing, t_ns, t)
    }

    /// A `"stop"` is flushed at once: it is often followed by the process going down. Holds and
    /// clamps can repeat every step, so they keep the normal cadence.
    pub fn safety(&mut self, t_ns: u64, e: &SafetyEvent) -> Result<()> {
        self.json(
            topics::SAFETY,
            "tacfilm.SafetyEvent",
            schema_safety,
            t_ns,
            e,
        )?;
        if e.kind == "stop" {
            self.flush()?;
        }
        Ok(())
    }

    /// The operator's verdict; flushed at once since it cannot be recorded again.
    pub fn label(&mut self, t_ns: u64, l: &Label) -> Result<()> {
        self.json(topics::LABEL, "tacfilm.Label", schema_label, t_ns, l)?;
        self.flush()
    }

    /// Closes the open chunk and hands everything to the kernel.
    pub fn flush(&mut self) -> Result<()> {
        self.w
            .flush()
            .with_context(|| format!("flushing {}", self.path.display()))?;
        self.pending_bytes = 0;
        self.window_start_ns = None;
        self.last_flush_wall = Instant::now();
        Ok(())
    }

    /// Writes the summary and footer and `fsync`s the file.
    pub fn finish(mut self) -> Result<()> {
        self.w
            .finish()
            .with_context(|| format!("finishing {}", self.path.display()))?;
        let file = self
            .w
            .into_inner()
            .into_inner()
            .map_err(|e| e.into_error())
            .with_context(|| format!("flushing {}", self.path.display()))?;
        file.sync_all()
            .with_context(|| format!("syncing {}", self.path.display()))?;
        Ok(())
    }

    fn json<T: Serialize>(
        &mut self,
        topic: &str,
        schema_name: &'static str,
        schema: fn() -> Value,
        t_ns: u64,
        value: &T,
    ) -> Result<()> {
        let id = self.channel(topic, schema_name, schema)?;
        let data = serde_json::to_vec(value)?;
        self.write(id, t_ns, &data)
    }

    fn channel(
        &mut self,
        topic: &str,
        schema_name: &'static str,
        schema: fn() -> Value,
    ) -> Result<u16> {
        if let Some(&(id, existing)) = self.channels.get(topic) {
            if existing != schema_name {
                bail!("topic {topic} already carries {existing}, not {schema_name}");
            }
            return Ok(id);
        }
        let schema_id =
            self.w
                .add_schema(schema_name, "jsonschema", &serde_json::to_vec(&schema())?)?;
        let id = self
            .w
            .add_channel(schema_id, topic, "json", &BTreeMap::new())?;
        self.channels.insert(topic.to_string(), (id, schema_name));
        Ok(id)
    }

    fn write(&mut self, channel_id: u16, t_ns: u64, data: &[u8]) -> Result<()> {
        let seq = self.sequence.entry(channel_id).or_insert(0);
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: *seq,
            log_time: t_ns,
            publish_time: t_ns,
        };
        *seq = seq.wrapping_add(1);
        self.w
            .write_to_known_channel(&header, data)
            .with_context(|| format!("writing to {}", self.path.display()))?;
        self.pending_bytes += data.len();

        // The window opens at the first message after a flush. A caller whose clock jumps back
        // restarts it rather than never flushing again.
        let start = match self.window_start_ns {
            Some(s) if s <= t_ns => s,
            _ => {
                self.window_start_ns = Some(t_ns);
                t_ns
            }
        };
        if t_ns - start >= FLUSH_INTERVAL_NS
            || self.pending_bytes >= FLUSH_BYTES
            || self.last_flush_wall.elapsed() >= Duration::from_nanos(FLUSH_INTERVAL_NS)
        {
            self.flush()?;
        }
        Ok(())
    }
}

fn split_ns(t_ns: u64) -> (u64, u64) {
    (t_ns / 1_000_000_000, t_ns % 1_000_000_000)
}

/// Orientation of a libfranka `O_T_EE` (column-major 4×4) as a unit quaternion `[x, y, z, w]`
/// with `w >= 0`.
pub fn quaternion_from_o_t_ee(m: &[f64; 16]) -> [f64; 4] {
    // Column-major: R[row][col] = m[col * 4 + row].
    let r = |row: usize, col: usize| m[col * 4 + row];
    let (r00, r11, r22) = (r(0, 0), r(1, 1), r(2, 2));
    let trace = r00 + r11 + r22;
    // Shepperd's method: divide by the largest of the four candidates to stay well-conditioned.
    let (x, y, z, w) = if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        (
            (r(2, 1) - r(1, 2)) / s,
            (r(0, 2) - r(2, 0)) / s,
            (r(1, 0) - r(0, 1)) / s,
            0.25 * s,
        )
    } else if r00 > r11 && r00 > r22 {
        let s = (1.0 + r00 - r11 - r22).sqrt() * 2.0;
        (
            0.25 * s,
            (r(0, 1) + r(1, 0)) / s,
            (r(0, 2) + r(2, 0)) / s,
            (r(2, 1) - r(1, 2)) / s,
        )
    } else if r11 > r22 {
        let s = (1.0 + r11 - r00 - r22).sqrt() * 2.0;
        (
            (r(0, 1) + r(1, 0)) / s,
            0.25 * s,
            (r(1, 2) + r(2, 1)) / s,
            (r(0, 2) - r(2, 0)) / s,
        )
    } else {
        let s = (1.0 + r22 - r00 - r11).sqrt() * 2.0;
        (
            (r(0, 2) + r(2, 0)) / s,
            (r(1, 2) + r(2, 1)) / s,
            0.25 * s,
            (r(1, 0) - r(0, 1)) / s,
        )
    };
    let n = (x * x + y * y + z * z + w * w).sqrt();
    let sign = if w < 0.0 { -1.0 } else { 1.0 };
    if n > 0.0 && n.is_finite() {
        [sign * x / n, sign * y / n, sign * z / n, sign * w / n]
    } else {
        [0.0, 0.0, 0.0, 1.0]
    }
}

// ---- schemas ----
//
// Foxglove recognizes its own schemas by name and reads JSON messages against them; the ones
// below follow foxglove-sdk's schemas/jsonschema (required fields only). Ours are documentation
// for other readers.

fn time_schema() -> Value {
    json!({
        "type": "object",
        "title": "time",
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}
        }
    })
}

fn numbers(n: Option<usize>, description: &str) -> Value {
    let mut v = json!({"type": "array", "items": {"type": "number"}, "description": description});
    if let Some(n) = n {
        v["minItems"] = json!(n);
        v["maxItems"] = json!(n);
    }
    v
}

fn schema_compressed_image() -> Value {
    json!({
        "title": "foxglove.CompressedImage",
        "description": "A compressed image",
        "type": "object",
        "properties": {
            "timestamp": time_schema(),
            "frame_id": {"type": "string", "description": "Frame of reference for the image"},
            "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
            "format": {"type": "string", "description": "Image format (jpeg, png)"}
        },
        "required": ["timestamp", "frame_id", "data", "format"]
    })
}

fn schema_joint_states() -> Value {
    json!({
        "title": "foxglove.JointStates",
        "description": "The state of a set of joints at a given time.",
        "type": "object",
        "properties": {
            "timestamp": time_schema(),
            "joints": {
                "type": "array",
                "items": {
                    "title": "foxglove.JointState",
                    "type": "object",
                    "properties": {
                        "name": {"type": "string"},
                        "position": {"type": "number", "description": "rad (revolute) or m (prismatic)"},
                        "velocity": {"type": "number", "description": "rad/s or m/s"},
                        "acceleration": {"type": "number"},
                        "effort": {"type": "number"}
                    },
                    "required": ["name"]
                }
            }
        },
        "required": ["timestamp", "joints"]
    })
}

fn schema_pose_in_frame() -> Value {
    let xyz = |title: &str| {
        json!({
            "title": title, "type": "object",
            "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
            "required": ["x", "y", "z"]
        })
    };
    json!({
        "title": "foxglove.PoseInFrame",
        "description": "A timestamped pose for an object or reference frame in 3D space",
        "type": "object",
        "properties": {
            "timestamp": time_schema(),
            "frame_id": {"type": "string"},
            "pose": {
                "title": "foxglove.Pose",
                "type": "object",
                "properties": {
                    "position": xyz("foxglove.Vector3"),
                    "orientation": {
                        "title": "foxglove.Quaternion", "type": "object",
                        "properties": {
                            "x": {"type": "number"}, "y": {"type": "number"},
                            "z": {"type": "number"}, "w": {"type": "number"}
                        },
                        "required": ["x", "y", "z", "w"]
                    }
                },
                "required": ["position", "orientation"]
            }
        },
        "required": ["timestamp", "frame_id", "pose"]
    })
}

fn schema_wrench() -> Value {
    json!({
        "title": "tacfilm.Wrench",
        "description": "O_F_ext_hat_K split into force and torque, base frame",
        "type": "object",
        "properties": {
            "force": numbers(Some(3), "N"),
            "torque": numbers(Some(3), "Nm"),
            "magnitude": {"type": "number", "description": "|force| in N"}
        },
        "required": ["force", "torque", "magnitude"]
    })
}

fn schema_meta() -> Value {
    let s = |d: &str| json!({"type": "string", "description": d});
    json!({
        "title": "tacfilm.EpisodeMeta",
        "type": "object",
        "properties": {
            "task": s("task name"),
            "method": s("policy variant"),
            "prompt": s("language instruction"),
            "checkpoint": s("checkpoint path or id"),
            "checkpoint_hash": s("checkpoint content hash"),
            "robot": s("robot model / host"),
            "hz": {"type": "number", "description": "target control rate"},
            "started_unix_ns": {"type": "integer"},
            "extra": {"type": "object", "additionalProperties": {"type": "string"}}
        },
        "required": ["task", "method", "prompt", "checkpoint", "checkpoint_hash", "robot", "hz", "started_unix_ns"]
    })
}

fn schema_observation() -> Value {
    json!({
        "title": "tacfilm.Observation",
        "type": "object",
        "properties": {
            "step": {"type": "integer"},
            "q": numbers(Some(7), "joint positions, rad"),
            "dq": numbers(Some(7), "joint velocities, rad/s"),
            "ee_pose": numbers(Some(16), "O_T_EE, column-major"),
            "wrench": numbers(Some(6), "O_F_ext_hat_K: force N, torque Nm"),
            "gripper_width": {"type": "number", "description": "m"},
            "gripper_closed": {"type": "boolean"}
        },
        "required": ["step", "q", "dq", "ee_pose", "wrench", "gripper_width", "gripper_closed"]
    })
}

fn schema_action() -> Value {
    json!({
        "title": "tacfilm.Action",
        "type": "object",
        "properties": {
            "step": {"type": "integer"},
            "chunk": {"type": "integer"},
            "index_in_chunk": {"type": "integer"},
            "action": numbers(None, "policy action, unnormalized"),
            "target_pose": numbers(Some(16), "commanded pose, column-major"),
            "gripper": {"type": "number"},
            "held": {"type": "boolean", "description": "safety held the arm instead"}
        },
        "required": ["step", "chunk", "index_in_chunk", "action", "target_pose", "gripper", "held"]
    })
}

fn schema_chunk() -> Value {
    let rows = |d: &str| json!({"type": "array", "items": {"type": "array", "items": {"type": "number"}}, "description": d});
    json!({
        "title": "tacfilm.Chunk",
        "type": "object",
        "properties": {
            "chunk": {"type": "integer"},
            "step": {"type": "integer"},
            "normalized": rows("model output, normalized"),
            "actions": rows("unnormalized actions"),
            "inference_ms": {"type": "number"}
        },
        "required": ["chunk", "step", "normalized", "actions", "inference_ms"]
    })
}

fn schema_film() -> Value {
    json!({
        "title": "tacfilm.Film",
        "type": "object",
        "properties": {
            "chunk": {"type": "integer"},
            "towers": {
                "type": "array",
                "items": {
                    "type": "array",
                    "items": {
                        "type": "object",
                        "properties": {
                            "block": {"type": "integer"},
                            "gamma_l2": {"type": "number"},
                            "beta_l2": {"type": "number"}
                        },
                        "required": ["block", "gamma_l2", "beta_l2"]
                    }
                }
            }
        },
        "required": ["chunk", "towers"]
    })
}

fn schema_tactile_pair() -> Value {
    json!({
        "title": "tacfilm.TactilePair",
        "type": "object",
        "properties": {
            "step": {"type": "integer"},
            "seq": {"type": "integer", "description": "sequence of the newest /tactile frame"},
            "prev_seq": {"type": "integer", "description": "sequence of the frame frame_stride before it"},
            "t_ns": {"type": "integer"},
            "prev_t_ns": {"type": "integer"}
        },
        "required": ["step", "seq", "prev_seq", "t_ns", "prev_t_ns"]
    })
}

fn schema_timing() -> Value {
    json!({
        "title": "tacfilm.Timing",
        "type": "object",
        "properties": {
            "step": {"type": "integer"},
            "period_ms": {"type": "number"},
            "obs_to_cmd_ms": {"type": "number"},
            "inference_ms": {"type": ["number", "null"]},
            "missed_ticks": {"type": "integer"}
        },
        "required": ["step", "period_ms", "obs_to_cmd_ms"]
    })
}

fn schema_safety() -> Value {
    json!({
        "title": "tacfilm.SafetyEvent",
        "type": "object",
        "properties": {
            "step": {"type": "integer"},
            "kind": {"type": "string", "enum": ["hold", "stop", "clamp", "discard"]},
            "reason": {"type": "string"}
        },
        "required": ["step", "kind", "reason"]
    })
}

pub(crate) fn schema_label() -> Value {
    json!({
        "title": "tacfilm.Label",
        "type": "object",
        "properties": {
            "success": {"type": "boolean"},
            "direct": {"type": "boolean", "description": "succeeded on the first attempt"},
            "note": {"type": "string"}
        },
        "required": ["success", "direct"]
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose_from_rot(r: [[f64; 3]; 3], t: [f64; 3]) -> [f64; 16] {
        let mut m = [0.0; 16];
        for row in 0..3 {
            for col in 0..3 {
                m[col * 4 + row] = r[row][col];
            }
            m[12 + row] = t[row];
        }
        m[15] = 1.0;
        m
    }

    fn close(a: [f64; 4], b: [f64; 4]) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12)
    }

    #[test]
    fn quaternions() {
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let id = pose_from_rot([[1., 0., 0.], [0., 1., 0.], [0., 0., 1.]], [0.3, 0.0, 0.5]);
        assert!(close(quaternion_from_o_t_ee(&id), [0., 0., 0., 1.]));
        // +90° about z: x -> y.
        let rz = pose_from_rot([[0., -1., 0.], [1., 0., 0.], [0., 0., 1.]], [0.; 3]);
        assert!(close(quaternion_from_o_t_ee(&rz), [0., 0., h, h]));
        // Franka's usual "gripper down" pose: 180° about x (trace -1, the r00 branch).
        let rx = pose_from_rot([[1., 0., 0.], [0., -1., 0.], [0., 0., -1.]], [0.; 3]);
        assert!(close(quaternion_from_o_t_ee(&rx), [1., 0., 0., 0.]));
        // 180° about y and about z exercise the other two branches.
        let ry = pose_from_rot([[-1., 0., 0.], [0., 1., 0.], [0., 0., -1.]], [0.; 3]);
        assert!(close(quaternion_from_o_t_ee(&ry), [0., 1., 0., 0.]));
        let rz2 = pose_from_rot([[-1., 0., 0.], [0., -1., 0.], [0., 0., 1.]], [0.; 3]);
        assert!(close(quaternion_from_o_t_ee(&rz2), [0., 0., 1., 0.]));
        // -90° about x: w stays positive, x negative.
        let rxm = pose_from_rot([[1., 0., 0.], [0., 0., 1.], [0., -1., 0.]], [0.; 3]);
        assert!(close(quaternion_from_o_t_ee(&rxm), [-h, 0., 0., h]));
        assert_eq!(quaternion_from_o_t_ee(&[f64::NAN; 16]), [0., 0., 0., 1.]);
    }

    #[test]
    fn can_move_to_a_logging_thread() {
        fn send<T: Send>() {}
        send::<EpisodeLog>();
    }

    #[test]
    fn refuses_to_overwrite_and_bad_formats() {
        let dir = std::env::temp_dir().join(format!("tacfilm-log-writer-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.mcap");
        let _ = std::fs::remove_file(&p);
        let mut log = EpisodeLog::create(&p, &EpisodeMeta::default()).unwrap();
        assert!(EpisodeLog::create(&p, &EpisodeMeta::default()).is_err());
        assert!(log.image("/cam", 1, "cam", "bmp", &[1, 2]).is_err());
        log.image("/cam", 1, "cam", "png", &[1, 2]).unwrap();
        // A topic keeps one schema.
        let l = Label::default();
        assert!(log.label(2, &l).is_ok());
        assert!(log
            .json("/cam", "tacfilm.Label", schema_label, 3, &l)
            .is_err());
        log.finish().unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
