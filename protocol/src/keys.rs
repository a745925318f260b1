//! Zenoh key expressions, built in one place.
//!
//! Every key lives under a configurable prefix (default [`KeySpace::DEFAULT_PREFIX`]) so two
//! fleets or experiments can share one network. Ids (agent, camera, object) are single key
//! chunks: non-empty, without `/`, and without Zenoh's wildcard or special characters.
//!
//! | key | message | publisher |
//! |---|---|---|
//! | `<prefix>/agent/<id>/transitions` | [`crate::TransitionBatch`] | agent |
//! | `<prefix>/agent/<id>/episodes` | [`crate::EpisodeSummary`] | agent |
//! | `<prefix>/agent/<id>/state` | [`crate::AgentState`] (down-sampled) | agent |
//! | `<prefix>/agent/<id>/status` | [`crate::AgentStatus`] | agent |
//! | `<prefix>/agent/<id>/primitive` | [`crate::PrimitiveSummary`] | agent |
//! | `<prefix>/agent/<id>/alive` | liveliness token | agent |
//! | `<prefix>/agent/<id>/ack` | [`crate::TransitionAck`] | learner |
//! | `<prefix>/agent/<id>/command` | [`crate::Command`] for one agent | operator |
//! | `<prefix>/command` | [`crate::Command`] for all agents | operator |
//! | `<prefix>/learner/policy` | [`crate::PolicyWeights`] (latest-only; also a queryable) | learner |
//! | `<prefix>/learner/metrics` | [`crate::LearnerMetrics`] | learner |
//! | `<prefix>/learner/alive` | liveliness token | learner |
//! | `<prefix>/vision/<camera>/target/<object>` | [`crate::PoseWithCovariance`] (per frame) | vision |
//! | `<prefix>/vision/<camera>/status/<object>` | [`crate::VisionStatus`] (per frame) | vision |
//! | `<prefix>/vision/<camera>/estimate/<object>` | queryable: [`crate::EstimateRequest`] → [`crate::PoseWithCovariance`] | vision |
//! | `<prefix>/robot/<robot>/state` | [`crate::RobotStateReport`] | robot controller |
//! | `<prefix>/robot/<robot>/target` | [`crate::TargetPose`] | agent (`external` adapter) |
//! | `<prefix>/robot/<robot>/model` | [`crate::RobotModel`] (queryable) | robot controller (`sim-arm`) |
//! | `<prefix>/robot/<robot>/links` | [`crate::RobotLinkPoses`] | robot controller (`sim-arm`) |
//! | `<prefix>/vision/<camera>/image` | [`crate::CameraImage`] | vision host (every `image_every`-th frame) |

use thiserror::Error;

/// Why a prefix or id cannot be used in a key expression.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum KeyError {
    #[error("id must not be empty")]
    Empty,
    #[error("id `{0}` contains `{1}`, which is not allowed in a key chunk")]
    BadChar(String, char),
    #[error(
        "prefix `{0}` must be non-empty chunks separated by `/`, without wildcards or a leading/trailing `/`"
    )]
    BadPrefix(String),
}

const FORBIDDEN: &[char] = &['/', '*', '$', '?', '#', '@', ' '];

/// Checks that `id` can be one key chunk.
pub fn check_id(id: &str) -> Result<(), KeyError> {
    if id.is_empty() {
        return Err(KeyError::Empty);
    }
    if let Some(c) = id.chars().find(|c| FORBIDDEN.contains(c) || c.is_control()) {
        return Err(KeyError::BadChar(id.to_string(), c));
    }
    Ok(())
}

/// The system's key expressions under one prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeySpace {
    prefix: String,
}

impl Default for KeySpace {
    fn default() -> Self {
        Self { prefix: Self::DEFAULT_PREFIX.to_string() }
    }
}

impl KeySpace {
    pub const DEFAULT_PREFIX: &'static str = "kgrl";

    /// A key space under `prefix` (one or more chunks, e.g. `lab1/insertion`).
    pub fn new(prefix: &str) -> Result<Self, KeyError> {
        if prefix.is_empty() || prefix.split('/').any(|c| check_id(c).is_err()) {
            return Err(KeyError::BadPrefix(prefix.to_string()));
        }
        Ok(Self { prefix: prefix.to_string() })
    }

    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    fn agent(&self, id: &str, leaf: &str) -> Result<String, KeyError> {
        check_id(id)?;
        Ok(format!("{}/agent/{id}/{leaf}", self.prefix))
    }

    pub fn agent_transitions(&self, id: &str) -> Result<String, KeyError> {
        self.agent(id, "transitions")
    }
    pub fn agent_episodes(&self, id: &str) -> Result<String, KeyError> {
        self.agent(id, "episodes")
    }
    pub fn agent_state(&self, id: &str) -> Result<String, KeyError> {
        self.agent(id, "state")
    }
    pub fn agent_status(&self, id: &str) -> Result<String, KeyError> {
        self.agent(id, "status")
    }
    pub fn agent_primitive(&self, id: &str) -> Result<String, KeyError> {
        self.agent(id, "primitive")
    }
    /// `<prefix>/agent/<id>/config`: the agent's `AgentRunConfig` (put once at start).
    pub fn agent_config(&self, id: &str) -> Result<String, KeyError> {
        self.agent(id, "config")
    }
    pub fn agent_alive(&self, id: &str) -> Result<String, KeyError> {
        self.agent(id, "alive")
    }
    pub fn agent_ack(&self, id: &str) -> Result<String, KeyError> {
        self.agent(id, "ack")
    }
    pub fn agent_command(&self, id: &str) -> Result<String, KeyError> {
        self.agent(id, "command")
    }

    /// `<prefix>/agent/*/<leaf>`: the same stream of every agent (for subscribers).
    pub fn all_agents(&self, leaf: &str) -> String {
        format!("{}/agent/*/{leaf}", self.prefix)
    }

    /// The agent id in a key of the form `<prefix>/agent/<id>/…`.
    pub fn agent_id_of<'a>(&self, key: &'a str) -> Option<&'a str> {
        let rest = key.strip_prefix(&self.prefix)?.strip_prefix("/agent/")?;
        let id = rest.split('/').next()?;
        (!id.is_empty()).then_some(id)
    }

    pub fn command_all(&self) -> String {
        format!("{}/command", self.prefix)
    }
    pub fn learner_policy(&self) -> String {
        format!("{}/learner/policy", self.prefix)
    }
    pub fn learner_metrics(&self) -> String {
        format!("{}/learner/metrics", self.prefix)
    }
    pub fn learner_alive(&self) -> String {
        format!("{}/learner/alive", self.prefix)
    }

    pub fn vision_target(&self, camera: &str, object: &str) -> Result<String, KeyError> {
        check_id(camera)?;
        check_id(object)?;
        Ok(format!("{}/vision/{camera}/target/{object}", self.prefix))
    }
    pub fn vision_status(&self, camera: &str, object: &str) -> Result<String, KeyError> {
        check_id(camera)?;
        check_id(object)?;
        Ok(format!("{}/vision/{camera}/status/{object}", self.prefix))
    }
    /// `<prefix>/vision/<camera>/image`: [`crate::CameraImage`]s for viewers.
    pub fn vision_image(&self, camera: &str) -> Result<String, KeyError> {
        check_id(camera)?;
        Ok(format!("{}/vision/{camera}/image", self.prefix))
    }
    pub fn vision_estimate(&self, camera: &str, object: &str) -> Result<String, KeyError> {
        check_id(camera)?;
        check_id(object)?;
        Ok(format!("{}/vision/{camera}/estimate/{object}", self.prefix))
    }
    pub fn robot_state(&self, robot: &str) -> Result<String, KeyError> {
        check_id(robot)?;
        Ok(format!("{}/robot/{robot}/state", self.prefix))
    }
    pub fn robot_target(&self, robot: &str) -> Result<String, KeyError> {
        check_id(robot)?;
        Ok(format!("{}/robot/{robot}/target", self.prefix))
    }
    /// The queryable of a controller's [`crate::RobotModel`].
    pub fn robot_model(&self, robot: &str) -> Result<String, KeyError> {
        check_id(robot)?;
        Ok(format!("{}/robot/{robot}/model", self.prefix))
    }
    pub fn robot_links(&self, robot: &str) -> Result<String, KeyError> {
        check_id(robot)?;
        Ok(format!("{}/robot/{robot}/links", self.prefix))
    }

    /// `<prefix>/vision/*/target/<object>`: estimates of one object from any camera.
    pub fn vision_target_any_camera(&self, object: &str) -> Result<String, KeyError> {
        check_id(object)?;
        Ok(format!("{}/vision/*/target/{object}", self.prefix))
    }
    /// The "estimate now" queryable of `object` on any camera (a wildcard, for `get`).
    pub fn vision_estimate_any_camera(&self, object: &str) -> Result<String, KeyError> {
        check_id(object)?;
        Ok(format!("{}/vision/*/estimate/{object}", self.prefix))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_built_under_the_prefix() {
        let k = KeySpace::new("lab1/sim").unwrap();
        assert_eq!(k.agent_transitions("a0").unwrap(), "lab1/sim/agent/a0/transitions");
        assert_eq!(k.agent_config("a0").unwrap(), "lab1/sim/agent/a0/config");
        assert_eq!(k.learner_policy(), "lab1/sim/learner/policy");
        assert_eq!(k.vision_target("cam0", "rj45").unwrap(), "lab1/sim/vision/cam0/target/rj45");
        assert_eq!(k.all_agents("transitions"), "lab1/sim/agent/*/transitions");
        assert_eq!(k.agent_id_of("lab1/sim/agent/a0/transitions"), Some("a0"));
        assert_eq!(k.agent_id_of("other/agent/a0/transitions"), None);
        assert_eq!(KeySpace::default().command_all(), "kgrl/command");
        assert_eq!(k.robot_state("r0").unwrap(), "lab1/sim/robot/r0/state");
        assert_eq!(k.robot_target("r0").unwrap(), "lab1/sim/robot/r0/target");
        assert!(k.robot_target("r/0").is_err());
        assert_eq!(k.robot_model("r0").unwrap(), "lab1/sim/robot/r0/model");
        assert_eq!(k.robot_links("r0").unwrap(), "lab1/sim/robot/r0/links");
        assert!(k.robot_links("r*").is_err());
    }

    #[test]
    fn bad_ids_and_prefixes_are_refused() {
        let k = KeySpace::default();
        assert_eq!(k.agent_state(""), Err(KeyError::Empty));
        assert_eq!(k.agent_state("a/b"), Err(KeyError::BadChar("a/b".into(), '/')));
        assert!(matches!(k.agent_state("a*"), Err(KeyError::BadChar(_, '*'))));
        assert!(k.vision_target("cam", "x$").is_err());
        for p in ["", "/x", "x/", "a//b", "a/**"] {
            assert_eq!(KeySpace::new(p), Err(KeyError::BadPrefix(p.into())), "{p}");
        }
    }
}
