//! `kgrl config router`: the learner host's Zenoh router config, with the access-control rules of
//! one fleet — its key prefix, its agents, and the robot controller each agent drives through
//! `--adapter external`. `deploy/zenoh/router.json5` is this module's output for the prefix
//! `kgrl` and agents `a0`–`a3` (a test keeps them equal); generate a file for any other fleet
//! rather than editing rules by hand.
//!
//! Subjects are certificate common names and usernames (never Zenoh ids): `agent-<id>`,
//! `robot-<robot id>`, `vision`, `operator`, `viz` — the identities `deploy/security/make-certs.sh`
//! issues. Rules, default deny:
//!
//! * agent `<id>`: puts its own transitions, episodes, state, status, primitive and run config,
//!   declares its liveliness token and answers queries for its primitive and its past episode
//!   summaries; hears its acks and
//!   commands, the weights, fleet-wide commands and the target poses; asks for the weights and for
//!   estimates; sees the learner's liveliness. With a robot: puts that robot's targets and hears
//!   its state;
//! * robot controller `<robot>`: puts its state and link poses, answers queries for its model
//!   (for viewers), hears its targets;
//! * `vision`: everything under `<prefix>/vision/**`;
//! * `operator`: puts commands, hears the agents' status;
//! * `viz` (and any observer, e.g. `kgrl ros2-bridge`): hears everything, puts nothing.

use std::fmt::Write as _;

use kgrl_protocol::KeySpace;
use thiserror::Error;

/// One fleet on the router.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FleetAcl {
    pub keys: KeySpace,
    /// Agent ids, each once.
    pub agents: Vec<String>,
    /// `(agent id, robot id)`: the robot controller the agent drives (`--adapter external`).
    pub robots: Vec<(String, String)>,
}

/// A fleet description the router config cannot be made from.
#[derive(Debug, Error, PartialEq)]
pub enum AclError {
    #[error("{0}")]
    Key(#[from] kgrl_protocol::KeyError),
    #[error("agent `{0}` is listed twice")]
    DuplicateAgent(String),
    #[error("robot `{robot}` is given to agent `{agent}`, which is not in --agents")]
    RobotOfUnknownAgent { agent: String, robot: String },
    #[error("robot `{0}` is given to two agents")]
    DuplicateRobot(String),
    #[error("agent `{0}` has two robots")]
    TwoRobots(String),
    #[error("--robot takes AGENT=ROBOT, got `{0}`")]
    BadRobotFlag(String),
    #[error("a fleet needs at least one agent")]
    NoAgents,
}

impl FleetAcl {
    /// The default fleet of the committed `deploy/zenoh/router.json5`.
    pub fn committed_default() -> Self {
        Self { keys: KeySpace::default(), agents: (0..4).map(|i| format!("a{i}")).collect(), robots: vec![] }
    }

    /// Parses `AGENT=ROBOT`.
    pub fn parse_robot(flag: &str) -> Result<(String, String), AclError> {
        match flag.split_once('=') {
            Some((a, r)) if !a.is_empty() && !r.is_empty() => Ok((a.to_string(), r.to_string())),
            _ => Err(AclError::BadRobotFlag(flag.to_string())),
        }
    }

    /// Checks ids (key chunks), duplicates, and that each robot belongs to a listed agent.
    pub fn check(&self) -> Result<(), AclError> {
        if self.agents.is_empty() {
            return Err(AclError::NoAgents);
        }
        for (i, a) in self.agents.iter().enumerate() {
            kgrl_protocol::keys::check_id(a)?;
            if self.agents[..i].contains(a) {
                return Err(AclError::DuplicateAgent(a.clone()));
            }
        }
        for (i, (agent, robot)) in self.robots.iter().enumerate() {
            kgrl_protocol::keys::check_id(robot)?;
            if !self.agents.contains(agent) {
                return Err(AclError::RobotOfUnknownAgent { agent: agent.clone(), robot: robot.clone() });
            }
            if self.robots[..i].iter().any(|(_, r)| r == robot) {
                return Err(AclError::DuplicateRobot(robot.clone()));
            }
            if self.robots[..i].iter().any(|(a, _)| a == agent) {
                return Err(AclError::TwoRobots(agent.clone()));
            }
        }
        Ok(())
    }

    fn robot_of(&self, agent: &str) -> Option<&str> {
        self.robots.iter().find(|(a, _)| a == agent).map(|(_, r)| r.as_str())
    }

    /// The whole router config (JSON5 with comments).
    pub fn router_json5(&self) -> Result<String, AclError> {
        self.check()?;
        let p = self.keys.prefix();
        let agent_list = match self.agents.as_slice() {
            [one] => one.clone(),
            [first, .., last] if self.agents.len() > 2 => format!("{first}..{last}"),
            many => many.join(", "),
        };
        let mut out = String::new();
        out.push_str(&header(p, &self.command_line(), &agent_list));
        out.push_str(
            "  access_control: {\n    enabled: true,\n    default_permission: \"deny\",\n    rules: [\n",
        );
        let mut policies = Vec::new();
        for a in &self.agents {
            let k = |leaf: &str| format!("{p}/agent/{a}/{leaf}");
            let _ = writeln!(out, "      // agent {a}: its own transitions, episodes, state, status, primitive and run config, nobody else's");
            rule(
                &mut out,
                &format!("agent-{a}-puts"),
                &["put"],
                "ingress",
                &["transitions", "episodes", "state", "status", "primitive", "config"].map(k),
            );
            rule(&mut out, &format!("agent-{a}-alive"), &["liveliness_token"], "ingress", &[k("alive")]);
            rule(
                &mut out,
                &format!("agent-{a}-serves"),
                &["declare_queryable", "reply"],
                "ingress",
                &[k("primitive"), k("episodes")],
            );
            out.push_str("      // its acknowledgements and the operator's commands for it\n");
            rule(
                &mut out,
                &format!("agent-{a}-inbox"),
                &["declare_subscriber"],
                "ingress",
                &[k("ack"), k("command")],
            );
            rule(&mut out, &format!("agent-{a}-inbox-in"), &["put"], "egress", &[k("ack"), k("command")]);
            let mut own: Vec<String> = ["puts", "alive", "serves", "inbox", "inbox-in"]
                .iter()
                .map(|r| format!("agent-{a}-{r}"))
                .collect();
            if let Some(r) = self.robot_of(a) {
                let _ = writeln!(
                    out,
                    "      // the robot controller it drives (--adapter external --robot-id {r})"
                );
                rule(
                    &mut out,
                    &format!("agent-{a}-drives"),
                    &["put"],
                    "ingress",
                    &[format!("{p}/robot/{r}/target")],
                );
                rule(
                    &mut out,
                    &format!("agent-{a}-feels"),
                    &["declare_subscriber"],
                    "ingress",
                    &[format!("{p}/robot/{r}/state")],
                );
                rule(
                    &mut out,
                    &format!("agent-{a}-feels-in"),
                    &["put"],
                    "egress",
                    &[format!("{p}/robot/{r}/state")],
                );
                own.extend(["drives", "feels", "feels-in"].iter().map(|x| format!("agent-{a}-{x}")));
            }
            policies.push((format!("agent-{a}"), own));
        }
        for (_, r) in &self.robots {
            let _ = writeln!(
                out,
                "      // robot controller {r}: only it reports that robot's state and link poses and answers for its model; it hears its targets"
            );
            rule(
                &mut out,
                &format!("robot-{r}-reports"),
                &["put"],
                "ingress",
                &[format!("{p}/robot/{r}/state"), format!("{p}/robot/{r}/links")],
            );
            rule(
                &mut out,
                &format!("robot-{r}-serves"),
                &["declare_queryable", "reply"],
                "ingress",
                &[format!("{p}/robot/{r}/model")],
            );
            rule(
                &mut out,
                &format!("robot-{r}-listens"),
                &["declare_subscriber"],
                "ingress",
                &[format!("{p}/robot/{r}/target")],
            );
            rule(
                &mut out,
                &format!("robot-{r}-listens-in"),
                &["put"],
                "egress",
                &[format!("{p}/robot/{r}/target")],
            );
        }
        let shared_in =
            [format!("{p}/learner/policy"), format!("{p}/command"), format!("{p}/vision/*/target/*")];
        let asks = [format!("{p}/learner/policy"), format!("{p}/vision/*/estimate/*")];
        let alive = [format!("{p}/learner/alive")];
        out.push_str("      // every agent: the policy weights, fleet-wide commands and the vision host's target poses\n");
        rule(&mut out, "agents-listen", &["declare_subscriber"], "ingress", &shared_in);
        rule(&mut out, "agents-hear", &["put"], "egress", &shared_in);
        out.push_str("      // the latest weights on start-up and \"estimate now\" from the vision host\n");
        rule(&mut out, "agents-ask", &["query"], "ingress", &asks);
        rule(&mut out, "agents-answers", &["reply"], "egress", &asks);
        out.push_str("      // whether the learner is up (lockstep between episodes)\n");
        rule(
            &mut out,
            "agents-learner-alive",
            &["declare_liveliness_subscriber", "liveliness_query"],
            "ingress",
            &alive,
        );
        rule(&mut out, "agents-learner-alive-in", &["liveliness_token", "reply"], "egress", &alive);
        out.push_str("      // vision: only it puts poses and statuses and answers estimate queries\n");
        rule(
            &mut out,
            "vision-publishes",
            &["put", "declare_queryable", "reply"],
            "ingress",
            &[format!("{p}/vision/**")],
        );
        rule(&mut out, "vision-asked", &["query"], "egress", &[format!("{p}/vision/**")]);
        out.push_str("      // operator: only it sends commands; it watches the agents' status\n");
        rule(
            &mut out,
            "operator-commands",
            &["put"],
            "ingress",
            &[format!("{p}/command"), format!("{p}/agent/*/command")],
        );
        rule(
            &mut out,
            "operator-watches",
            &["declare_subscriber"],
            "ingress",
            &[format!("{p}/agent/*/status")],
        );
        rule(&mut out, "operator-sees", &["put"], "egress", &[format!("{p}/agent/*/status")]);
        out.push_str("      // viz (and any observer): reads everything, puts nothing\n");
        rule(
            &mut out,
            "viz-reads",
            &["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"],
            "ingress",
            &[format!("{p}/**")],
        );
        rule(&mut out, "viz-receives", &["put", "liveliness_token", "reply"], "egress", &[format!("{p}/**")]);
        out.push_str("    ],\n    subjects: [\n");
        let mut subjects: Vec<String> = self.agents.iter().map(|a| format!("agent-{a}")).collect();
        subjects.extend(self.robots.iter().map(|(_, r)| format!("robot-{r}")));
        subjects.extend(["vision", "operator", "viz"].map(String::from));
        for s in &subjects {
            let _ = writeln!(
                out,
                "      {{\"id\": {s:?}, \"cert_common_names\": [{s:?}], \"usernames\": [{s:?}]}},"
            );
        }
        out.push_str("    ],\n    policies: [\n");
        let agent_shared = [
            "agents-listen",
            "agents-hear",
            "agents-ask",
            "agents-answers",
            "agents-learner-alive",
            "agents-learner-alive-in",
        ];
        for (id, mut rules) in policies {
            rules.extend(agent_shared.map(String::from));
            policy(&mut out, &id, &rules);
        }
        for (_, r) in &self.robots {
            policy(
                &mut out,
                &format!("robot-{r}"),
                &["reports", "serves", "listens", "listens-in"].map(|x| format!("robot-{r}-{x}")),
            );
        }
        policy(&mut out, "vision", &["vision-publishes", "vision-asked"].map(String::from));
        policy(
            &mut out,
            "operator",
            &["operator-commands", "operator-watches", "operator-sees"].map(String::from),
        );
        policy(&mut out, "viz", &["viz-reads", "viz-receives"].map(String::from));
        out.push_str("    ],\n  },\n}\n");
        Ok(out)
    }

    /// The `kgrl config router` command line that makes this file.
    pub fn command_line(&self) -> String {
        let mut c =
            format!("kgrl config router --prefix {} --agents {}", self.keys.prefix(), self.agents.join(","));
        for (a, r) in &self.robots {
            let _ = write!(c, " --robot {a}={r}");
        }
        c
    }
}

fn list(items: &[String]) -> String {
    items.iter().map(|s| format!("{s:?}")).collect::<Vec<_>>().join(", ")
}

fn rule(out: &mut String, id: &str, messages: &[&str], flow: &str, keys: &[String]) {
    let messages: Vec<String> = messages.iter().map(|m| m.to_string()).collect();
    let _ = writeln!(
        out,
        "      {{\"id\": {id:?}, \"messages\": [{}], \"flows\": [{flow:?}], \"permission\": \"allow\", \"key_exprs\": [{}]}},",
        list(&messages),
        list(keys)
    );
}

fn policy(out: &mut String, id: &str, rules: &[String]) {
    let _ = writeln!(out, "      {{\"id\": {id:?}, \"subjects\": [{id:?}], \"rules\": [{}]}},", list(rules));
}

fn header(prefix: &str, command_line: &str, agents: &str) -> String {
    format!(
        r#"// Zenoh config of the LEARNER HOST: a router (the learner process itself, `learner --mode router`
// or this file) that every agent, the vision host, the operator and viz connect to as clients.
//
//   learner --config deploy/zenoh/router.json5 --tls-certs /etc/kgrl/certs --identity learner \
//           --users-file /etc/kgrl/certs/users.txt
//
// Security (method: zenoh's TLS link, user/password authentication and access control):
// * every link is TLS with mutual authentication: a peer without a certificate signed by the
//   fleet's CA (deploy/security/make-certs.sh) cannot connect;
// * every session also authenticates with a username and password (`users.txt`);
// * access control on this router, default deny, subjects by certificate common name AND
//   username (never by Zenoh id, which any process can choose): an agent may only put its own
//   transitions, episodes, state and status and subscribe to the policy weights and commands;
//   only this host (the learner) puts weights; only `vision` puts poses; only `operator` sends
//   commands; `viz` reads everything and puts nothing.
// The learner's own session is local to this router, so it needs no rule.
//
// Generated by `{command_line}`
// (fleet prefix `{prefix}`, agents {agents}). For another fleet — more agents, robot controllers
// (`--robot AGENT=ROBOT`), or a second fleet on the same network with its own `--prefix` — run
// `kgrl config router` with its list instead of editing the rules, and issue the identities with
// `make-certs.sh DIR agent-<id> robot-<robot>`.
//
// The connection flags override this file: `--listen`, `--tls-certs`, `--identity`,
// `--users-file` fill in the endpoint and the certificate paths below.
{{
  mode: "router",
  listen: {{
    // Every interface, TLS only. `--listen tls/10.0.0.2:7447` to pick one.
    endpoints: ["tls/0.0.0.0:7447"],
  }},
  connect: {{ endpoints: [] }},
  scouting: {{
    // Explicit endpoints only: no multicast discovery, no gossip.
    multicast: {{ enabled: false }},
    gossip: {{ enabled: false }},
  }},
  transport: {{
    // Same-host peers that both enable shared memory receive the learner's policy pushes as
    // descriptors of chunks in its POSIX shared-memory pool (/dev/shm, owner-only, 4 MiB) instead
    // of 270 kB through the socket each; links to other hosts get the bytes. Zenoh's implicit
    // copying of every large message into a pool of the sender (`transport_optimization`) stays
    // off: every receiver would map and lock every sender's pool. `--no-shared-memory` on any
    // binary sets `enabled: false`; so does a process whose `ulimit -l` is below 8 MiB.
    shared_memory: {{
      enabled: true,
      transport_optimization: {{ enabled: false }},
    }},
    link: {{
      tx: {{
        // Batches each link may queue per priority (Zenoh's default 2, at most 16). A policy push
        // (about 270 kB) is 5 batches; with room for all of them a push to many agents does not
        // wait on each link's writer in turn (BENCHMARKS.md, "Fleet").
        queue: {{ size: {{ data: 16 }} }},
      }},
      tls: {{
        // Filled in by `--tls-certs DIR --identity learner`: DIR/ca.pem, DIR/learner.pem,
        // DIR/learner-key.pem. Or write the paths here.
        root_ca_certificate: null,
        listen_certificate: null,
        listen_private_key: null,
        // Clients must present a certificate signed by the CA (mutual TLS): the common name is
        // the subject of the access control below.
        enable_mtls: true,
        // Clients connect to this host's name or address as in its certificate.
        verify_name_on_connect: true,
        close_link_on_expiration: true,
      }},
    }},
    auth: {{
      usrpwd: {{
        // `user:password` per line; `--users-file` sets it.
        dictionary_file: null,
      }},
    }},
  }},
"#
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn repo_file(rel: &str) -> String {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
        std::fs::read_to_string(root.join(rel)).unwrap()
    }

    #[test]
    fn the_committed_router_config_is_the_generators_output() {
        let generated = FleetAcl::committed_default().router_json5().unwrap();
        assert!(
            generated == repo_file("deploy/zenoh/router.json5"),
            "deploy/zenoh/router.json5 differs from `kgrl config router --prefix kgrl --agents a0,a1,a2,a3`; regenerate it"
        );
    }

    #[test]
    fn the_output_is_a_zenoh_config_whose_rules_name_the_fleet() {
        let fleet = FleetAcl {
            keys: KeySpace::new("lab/b").unwrap(),
            agents: vec!["a7".into(), "left-arm".into()],
            robots: vec![("a7".into(), "r7".into())],
        };
        let text = fleet.router_json5().unwrap();
        let config = zenoh::Config::from_json5(&text).expect("a valid zenoh config");
        let acl: serde_json::Value =
            serde_json::from_str(&config.get_json("access_control").unwrap()).unwrap();
        let rules = acl["rules"].as_array().unwrap();
        let keys_of = |id: &str| -> Vec<String> {
            let r = rules.iter().find(|r| r["id"] == id).unwrap_or_else(|| panic!("rule {id}"));
            r["key_exprs"].as_array().unwrap().iter().map(|k| k.as_str().unwrap().to_string()).collect()
        };
        assert_eq!(keys_of("agent-a7-drives"), ["lab/b/robot/r7/target"]);
        assert_eq!(keys_of("robot-r7-reports"), ["lab/b/robot/r7/state", "lab/b/robot/r7/links"]);
        assert_eq!(keys_of("robot-r7-serves"), ["lab/b/robot/r7/model"]);
        assert_eq!(keys_of("agent-left-arm-puts")[0], "lab/b/agent/left-arm/transitions");
        assert!(rules.iter().all(|r| r["key_exprs"]
            .as_array()
            .unwrap()
            .iter()
            .all(|k| k.as_str().unwrap().starts_with("lab/b/"))));
        // Every rule a policy names exists; every subject has a policy.
        let ids: Vec<&str> = rules.iter().map(|r| r["id"].as_str().unwrap()).collect();
        let policies = acl["policies"].as_array().unwrap();
        for p in policies {
            for r in p["rules"].as_array().unwrap() {
                assert!(ids.contains(&r.as_str().unwrap()), "policy {} names unknown rule {r}", p["id"]);
            }
        }
        let subjects: Vec<&str> =
            acl["subjects"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap()).collect();
        assert_eq!(subjects, ["agent-a7", "agent-left-arm", "robot-r7", "vision", "operator", "viz"]);
        assert_eq!(policies.len(), subjects.len());
        // The agent without a robot has no robot rule.
        assert!(!ids.contains(&"agent-left-arm-drives"));
    }

    #[test]
    fn bad_fleets_are_refused_with_the_reason() {
        let base = FleetAcl::committed_default();
        let dup = FleetAcl { agents: vec!["a0".into(), "a0".into()], ..base.clone() };
        assert_eq!(dup.router_json5(), Err(AclError::DuplicateAgent("a0".into())));
        let stray = FleetAcl { robots: vec![("a9".into(), "r0".into())], ..base.clone() };
        assert!(matches!(stray.router_json5(), Err(AclError::RobotOfUnknownAgent { .. })));
        let shared =
            FleetAcl { robots: vec![("a0".into(), "r0".into()), ("a1".into(), "r0".into())], ..base.clone() };
        assert_eq!(shared.router_json5(), Err(AclError::DuplicateRobot("r0".into())));
        let wild = FleetAcl { agents: vec!["a*".into()], ..base.clone() };
        assert!(matches!(wild.router_json5(), Err(AclError::Key(_))));
        assert_eq!(FleetAcl { agents: vec![], ..base }.router_json5(), Err(AclError::NoAgents));
        assert_eq!(FleetAcl::parse_robot("a0=r0"), Ok(("a0".into(), "r0".into())));
        assert_eq!(FleetAcl::parse_robot("a0"), Err(AclError::BadRobotFlag("a0".into())));
    }
}
