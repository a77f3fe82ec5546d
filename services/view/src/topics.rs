//! The testbed's Foxglove channels on one context, and what each frame logs on them. A live
//! view (the WebSocket server) and a recording (MCAP) are sinks of the same context, so
//! they carry the same channels and messages. Every message is logged at its frame's
//! capture stamp (CLOCK_MONOTONIC), live and recorded alike.

use std::sync::Arc;

use foxglove::messages::{FrameTransforms, ImageAnnotations, PoseInFrame, RawImage, SceneUpdate};
use foxglove::{Channel, ChannelBuilder, Context, PartialMetadata, RawChannel, Schema};
use serde::Serialize;
use testbed_config::{Config, Light};
use testbed_estimator::record::RunRow;
use testbed_scene::body::Body;

use crate::messages::{self, FrameFigures, StageFigures, CAMERA_ESTIMATE, CAMERA_TRUTH};
use crate::scene;

/// Topic names: what a layout refers to.
pub mod topic {
    pub const IMAGE: &str = "/camera/image";
    pub const LANDMARKS: &str = "/camera/landmarks";
    pub const TF: &str = "/tf";
    pub const ESTIMATE: &str = "/pose/estimate";
    pub const TRUTH: &str = "/pose/truth";
    pub const RIG_SCENE: &str = "/scene/rig";
    pub const ESTIMATE_SCENE: &str = "/scene/estimate";
    pub const FRAME: &str = "/testbed/frame";
    pub const STAGE: &str = "/testbed/stage";
    pub const ALL: [&str; 9] =
        [IMAGE, LANDMARKS, TF, ESTIMATE, TRUTH, RIG_SCENE, ESTIMATE_SCENE, FRAME, STAGE];
}

/// A JSON channel whose schema is derived from a sample of its record.
struct JsonChannel(Arc<RawChannel>);

impl JsonChannel {
    fn new(
        ctx: &Arc<Context>,
        topic: &str,
        sample: &impl Serialize,
    ) -> Result<Self, foxglove::FoxgloveError> {
        let schema = Schema::new(
            topic.trim_start_matches('/'),
            "jsonschema",
            messages::json_schema(topic, sample),
        );
        Ok(JsonChannel(
            ChannelBuilder::new(topic)
                .context(ctx)
                .message_encoding("json")
                .schema(schema)
                .build_raw()?,
        ))
    }

    fn log(&self, record: &impl Serialize, t_ns: u64) {
        if self.0.has_sinks() {
            if let Ok(bytes) = serde_json::to_vec(record) {
                self.0.log_with_meta(&bytes, PartialMetadata::with_log_time(t_ns));
            }
        }
    }
}

/// The rig's static scene, kept to be logged again for each new subscriber of the live view
/// (the protocol has no latched messages).
pub struct Static {
    pub body: foxglove::messages::SceneEntity,
    pub rig: foxglove::messages::SceneEntity,
}

impl Static {
    pub fn new(config: &Config, body: &Body) -> Self {
        let t = messages::stamp(0);
        Static { body: scene::body_mesh(config, body, t), rig: scene::rig_entity(config, t) }
    }
}

pub struct Topics {
    config: Config,
    image: Channel<RawImage>,
    landmarks: Channel<ImageAnnotations>,
    tf: Channel<FrameTransforms>,
    estimate: Channel<PoseInFrame>,
    truth: Channel<PoseInFrame>,
    rig_scene: Channel<SceneUpdate>,
    estimate_scene: Channel<SceneUpdate>,
    frame: JsonChannel,
    stage: JsonChannel,
    /// The image's downsampling factor (the annotations are scaled to it).
    pub downsample: usize,
}

impl Topics {
    pub fn new(
        ctx: &Arc<Context>,
        config: &Config,
        downsample: usize,
    ) -> Result<Self, foxglove::FoxgloveError> {
        let ch = |t: &str| ChannelBuilder::new(t).context(ctx);
        Ok(Topics {
            config: config.clone(),
            image: ch(topic::IMAGE).build(),
            landmarks: ch(topic::LANDMARKS).build(),
            tf: ch(topic::TF).build(),
            estimate: ch(topic::ESTIMATE).build(),
            truth: ch(topic::TRUTH).build(),
            rig_scene: ch(topic::RIG_SCENE).build(),
            estimate_scene: ch(topic::ESTIMATE_SCENE).build(),
            frame: JsonChannel::new(ctx, topic::FRAME, &FrameFigures::default())?,
            stage: JsonChannel::new(ctx, topic::STAGE, &StageFigures::default())?,
            downsample: downsample.max(1),
        })
    }

    /// The body, the rail and the turntable (frame-independent: stamped at `t_ns`).
    pub fn log_static(&self, s: &Static, t_ns: u64) {
        let t = messages::stamp(t_ns);
        let with_time = |e: &foxglove::messages::SceneEntity| {
            let mut e = e.clone();
            e.timestamp = Some(t);
            e
        };
        self.rig_scene
            .log_with_time(&messages::scene(vec![with_time(&s.body), with_time(&s.rig)]), t_ns);
    }

    /// One estimate: both poses (as poses and as transforms), the rig's turn, the 3-sigma
    /// ellipsoid and the frame's figures.
    pub fn log_row(&self, r: &RunRow) {
        let t_ns = r.t_captured_ns;
        let t = messages::stamp(t_ns);
        let (est, truth) = (r.estimate(), r.truth());
        self.estimate.log_with_time(&messages::pose_in_body(&est, t), t_ns);
        self.truth.log_with_time(&messages::pose_in_body(&truth, t), t_ns);
        let turn = r.turntable_deg.to_radians();
        self.tf.log_with_time(
            &FrameTransforms {
                transforms: vec![
                    messages::camera_transform(&est, CAMERA_ESTIMATE, t),
                    messages::camera_transform(&truth, CAMERA_TRUTH, t),
                    scene::rig_transform(&self.config, turn, t),
                ],
            },
            t_ns,
        );
        let light = Light {
            level: r.light_level,
            arm_rad: r.light_arm_deg.to_radians(),
            elevation_rad: r.light_elevation_deg.to_radians(),
        };
        let mut entities: Vec<_> =
            messages::covariance_ellipsoid(&est.p, &r.cov_position(), t).into_iter().collect();
        entities.extend(scene::light_entity(&self.config, &light, turn, t));
        self.estimate_scene.log_with_time(&messages::scene(entities), t_ns);
        self.frame.log(&FrameFigures::of(r), t_ns);
    }

    /// Whether anyone takes the image: a live view downsamples a frame only then.
    pub fn wants_image(&self) -> bool {
        self.image.has_sinks()
    }

    pub fn log_image(&self, image: &RawImage, t_ns: u64) {
        self.image.log_with_time(image, t_ns);
    }

    pub fn log_landmarks(&self, drawn: &[messages::Drawn], t_ns: u64) {
        let a = messages::annotations(drawn, self.downsample, messages::stamp(t_ns));
        self.landmarks.log_with_time(&a, t_ns);
    }

    pub fn log_stage(&self, s: &StageFigures, t_ns: u64) {
        self.stage.log(s, t_ns);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every topic and field the committed Foxglove layout names exists: a renamed field
    /// would leave a panel silently empty.
    #[test]
    fn the_committed_layout_names_only_channels_and_fields_that_exist() {
        let text = include_str!("../../../deploy/foxglove/testbed-layout.json");
        let layout: serde_json::Value = serde_json::from_str(text).unwrap();
        let frame = serde_json::to_value(FrameFigures::default()).unwrap();
        let mut named = 0;
        let mut check = |s: &str| {
            if !s.starts_with('/') {
                return;
            }
            let (t, path) = s.split_once('.').unwrap_or((s, ""));
            assert!(topic::ALL.contains(&t), "{s}: no such topic");
            if !path.is_empty() {
                assert_eq!(t, topic::FRAME, "{s}");
                let mut v = &frame;
                for key in path.split('.') {
                    v = v.get(key).unwrap_or_else(|| panic!("{s}: no field {key}"));
                }
            }
            named += 1;
        };
        fn walk(v: &serde_json::Value, f: &mut dyn FnMut(&str)) {
            match v {
                serde_json::Value::String(s) => f(s),
                serde_json::Value::Array(a) => a.iter().for_each(|v| walk(v, f)),
                serde_json::Value::Object(m) => m.iter().for_each(|(k, v)| {
                    f(k);
                    walk(v, f)
                }),
                _ => {}
            }
        }
        walk(&layout, &mut check);
        assert!(named > 15, "the layout names only {named} topics and fields");
    }
}
