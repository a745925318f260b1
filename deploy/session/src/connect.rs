//! Zenoh session configuration shared by every binary (`learner`, `robot-agent`, `vision`, `viz`,
//! the launcher): the same connection flags everywhere, the embedded single-machine default, and
//! a config file for anything else.
//!
//! Default (no flags): peer mode, multicast and gossip scouting off, no endpoints. The launcher
//! gives the first process a `--listen tcp/127.0.0.1:<port>` and the others `--connect` to it:
//! peer-to-peer on loopback, no router needed.
//!
//! Zenoh is built with its `shared-memory` feature and every config here enables shared memory
//! but not Zenoh's implicit copying of large messages into it: the learner puts its policy
//! pushes from a pool of its own ([`crate::shared_memory`]), so agents on the same host receive
//! a descriptor instead of 270 kB through loopback TCP each. `--no-shared-memory` turns it off,
//! and so does a process that may not lock enough memory (with a warning); a peer on another
//! host gets the bytes either way.

use clap::Args;
use thiserror::Error;

use kgrl_protocol::KeySpace;

use zenoh::Wait;

/// The connection flags every binary of the system takes. `Default` is no flags at all (the
/// default prefix, [`KeySpace::DEFAULT_PREFIX`]).
///
/// Serialises (for a settings file) with each flag's id as its key.
#[derive(Debug, Clone, Args, PartialEq, serde::Serialize)]
pub struct ConnectArgs {
    /// A Zenoh JSON5 config file (see deploy/zenoh/*.json5); the flags below override it.
    #[arg(long, value_name = "FILE")]
    pub config: Option<std::path::PathBuf>,
    /// Endpoint(s) to connect to, e.g. `tcp/127.0.0.1:7447` (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Endpoint(s) to listen on, e.g. `tcp/127.0.0.1:7447` (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Zenoh mode (default: a config file's, else `peer`).
    #[arg(long, value_enum)]
    pub mode: Option<Mode>,
    /// Key-expression prefix of this fleet / experiment.
    #[arg(long, default_value = KeySpace::DEFAULT_PREFIX)]
    pub prefix: String,
    /// Log every message this process sees under `<prefix>/**` to this MCAP file (written as
    /// `FILE.part`, renamed on exit; read it with `kgrl log`). The flag is parsed here; the
    /// recorder is `kgrl_log::McapRecorder::for_connect_args`.
    #[arg(long, value_name = "FILE")]
    pub mcap: Option<std::path::PathBuf>,
    /// Never exchange payloads through shared memory with peers on the same host (Zenoh's
    /// `transport/shared_memory/enabled = false`, over a config file's setting too). By default
    /// the learner's policy pushes to a same-host peer travel as descriptors of chunks in its
    /// POSIX shared-memory pool (`/dev/shm`, owner-only), not as bytes through the socket; every
    /// other message (transition batches included) goes through the socket, and links to other
    /// hosts are unaffected either way.
    #[arg(long)]
    pub no_shared_memory: bool,
    #[command(flatten)]
    #[serde(flatten)]
    pub security: SecurityArgs,
}

impl Default for ConnectArgs {
    fn default() -> Self {
        Self {
            config: None,
            connect: vec![],
            listen: vec![],
            mode: None,
            prefix: KeySpace::DEFAULT_PREFIX.to_string(),
            mcap: None,
            no_shared_memory: false,
            security: SecurityArgs::default(),
        }
    }
}

/// The Zenoh session mode (`--mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Talks to other peers directly (the default; a router is optional).
    Peer,
    /// Connects to one router or peer and talks only through it.
    Client,
    /// Routes for clients and peers (the learner host's `deploy/zenoh/router.json5`).
    Router,
}

impl Mode {
    /// The name Zenoh's config and this flag use.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// TLS and user/password authentication (every binary; see deploy/zenoh/ and
/// deploy/security/).
#[derive(Debug, Clone, Default, Args, PartialEq, serde::Serialize)]
pub struct SecurityArgs {
    /// TLS with mutual authentication: the folder of `deploy/security/make-certs.sh` (`ca.pem`,
    /// `<identity>.pem`, `<identity>-key.pem`). Needs `--identity`; use `tls/HOST:PORT`
    /// endpoints.
    #[arg(long, value_name = "DIR", requires = "identity")]
    pub tls_certs: Option<std::path::PathBuf>,
    /// This process's identity: its certificate's common name and its Zenoh username, the
    /// subject the learner host's access control knows (`learner`, `vision`, `operator`, `viz`,
    /// `agent-<id>`).
    #[arg(long, value_name = "NAME")]
    pub identity: Option<String>,
    /// User/password authentication as `--identity`, the password read from this file (first
    /// line).
    #[arg(long, value_name = "FILE", requires = "identity")]
    pub password_file: Option<std::path::PathBuf>,
    /// The router's user/password dictionary (`user:password` per line): sessions that
    /// connect to it must authenticate.
    #[arg(long, value_name = "FILE")]
    pub users_file: Option<std::path::PathBuf>,
}

/// Why a session could not be configured or opened.
#[derive(Debug, Error)]
pub enum SessionError {
    #[error("zenoh config file {path}: {message}")]
    ConfigFile { path: String, message: String },
    #[error("zenoh config key `{key}`: {message}")]
    ConfigKey { key: String, message: String },
    #[error("endpoint `{0}` must look like `tcp/HOST:PORT` (or `tls/HOST:PORT`)")]
    BadEndpoint(String),
    #[error("key prefix: {0}")]
    BadPrefix(#[from] kgrl_protocol::KeyError),
    #[error("opening the zenoh session failed: {0}")]
    Open(String),
    #[error("{flag} {path}: {message}")]
    SecurityFile { flag: &'static str, path: String, message: String },
    #[error("--identity `{0}` must be letters, digits, `.`, `_` or `-`")]
    BadIdentity(String),
}

impl ConnectArgs {
    /// Flags for a peer that listens on `endpoint` (loopback default of the launcher).
    pub fn listening(endpoint: &str) -> Self {
        Self { listen: vec![endpoint.to_string()], ..Self::default() }
    }

    /// Flags for a peer that connects to `endpoint`.
    pub fn connecting(endpoint: &str) -> Self {
        Self { connect: vec![endpoint.to_string()], ..Self::default() }
    }

    /// The key space named by `--prefix`.
    pub fn key_space(&self) -> Result<KeySpace, SessionError> {
        Ok(KeySpace::new(&self.prefix)?)
    }

    /// These flags as command-line arguments, to hand to a child process.
    pub fn to_args(&self) -> Vec<String> {
        let mut out = Vec::new();
        if let Some(c) = &self.config {
            out.extend(["--config".to_string(), c.display().to_string()]);
        }
        for e in &self.connect {
            out.extend(["--connect".to_string(), e.clone()]);
        }
        for e in &self.listen {
            out.extend(["--listen".to_string(), e.clone()]);
        }
        if let Some(m) = self.mode {
            out.extend(["--mode".to_string(), m.to_string()]);
        }
        out.extend(["--prefix".to_string(), self.prefix.clone()]);
        if let Some(p) = &self.mcap {
            out.extend(["--mcap".to_string(), p.display().to_string()]);
        }
        if self.no_shared_memory {
            out.push("--no-shared-memory".to_string());
        }
        for (flag, v) in [
            ("--tls-certs", self.security.tls_certs.as_ref().map(|p| p.display().to_string())),
            ("--identity", self.security.identity.clone()),
            ("--password-file", self.security.password_file.as_ref().map(|p| p.display().to_string())),
            ("--users-file", self.security.users_file.as_ref().map(|p| p.display().to_string())),
        ] {
            if let Some(v) = v {
                out.extend([flag.to_string(), v]);
            }
        }
        out
    }

    /// Builds the Zenoh config: file (if any), then the embedded defaults for anything the file
    /// leaves unset is *not* applied — a file is taken as the user's full intent — then the flags.
    pub fn zenoh_config(&self) -> Result<zenoh::Config, SessionError> {
        let mut config = match &self.config {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| SessionError::ConfigFile {
                path: path.display().to_string(),
                message: e.to_string(),
            })?,
            None => {
                let mut c = zenoh::Config::default();
                insert(&mut c, "mode", "\"peer\"")?;
                insert(&mut c, "scouting/multicast/enabled", "false")?;
                insert(&mut c, "scouting/gossip/enabled", "false")?;
                insert(&mut c, "listen/endpoints", "[]")?;
                insert(&mut c, "connect/endpoints", "[]")?;
                // Room for a whole policy push (5 batches) per link; as in deploy/zenoh/*.json5.
                insert(&mut c, "transport/link/tx/queue/size/data", "16")?;
                // Shared memory only where the application allocates it (the learner's pushes,
                // `crate::shared_memory`); as in deploy/zenoh/*.json5.
                insert(&mut c, "transport/shared_memory/transport_optimization/enabled", "false")?;
                c
            }
        };
        if let Some(mode) = self.mode {
            insert(&mut config, "mode", &format!("\"{mode}\""))?;
        }
        for (key, endpoints) in [("connect/endpoints", &self.connect), ("listen/endpoints", &self.listen)] {
            if endpoints.is_empty() {
                continue;
            }
            for e in endpoints {
                check_endpoint(e)?;
            }
            let list = serde_json::to_string(endpoints).expect("strings serialise");
            insert(&mut config, key, &list)?;
        }
        if self.no_shared_memory {
            insert(&mut config, "transport/shared_memory/enabled", "false")?;
        } else if crate::shared_memory::enabled_in(&config) {
            if let Err(why) = crate::shared_memory::memlock_allows_shared_memory() {
                tracing::warn!(
                    "shared memory off: {why} (raise it with `ulimit -l` or systemd's LimitMEMLOCK=, \
                     or pass --no-shared-memory to silence this)"
                );
                insert(&mut config, "transport/shared_memory/enabled", "false")?;
            }
        }
        self.security.apply(&mut config)?;
        Ok(config)
    }

    /// Opens the session, from async code.
    pub async fn open(&self) -> Result<zenoh::Session, SessionError> {
        let config = self.zenoh_config()?;
        zenoh::open(config).await.map_err(|e| SessionError::Open(e.to_string()))
    }

    /// Opens the session, from blocking code (the agent's, the vision pipeline's threads).
    pub fn open_blocking(&self) -> Result<zenoh::Session, SessionError> {
        let config = self.zenoh_config()?;
        zenoh::open(config).wait().map_err(|e| SessionError::Open(e.to_string()))
    }
}

impl SecurityArgs {
    /// `--tls-certs`, `--password-file`, `--users-file` into `config`. The files must exist and
    /// be readable, so that a typo is named here and not as a refused connection later.
    pub fn apply(&self, config: &mut zenoh::Config) -> Result<(), SessionError> {
        let check = |flag: &'static str, p: &std::path::Path| -> Result<String, SessionError> {
            std::fs::metadata(p).map_err(|e| SessionError::SecurityFile {
                flag,
                path: p.display().to_string(),
                message: e.to_string(),
            })?;
            Ok(serde_json::to_string(&p.display().to_string()).expect("strings serialise"))
        };
        if let Some(id) = &self.identity {
            if id.is_empty() || !id.chars().all(|c| c.is_ascii_alphanumeric() || "._-".contains(c)) {
                return Err(SessionError::BadIdentity(id.clone()));
            }
        }
        if let Some(dir) = &self.tls_certs {
            let id = self.identity.as_deref().unwrap_or_default();
            let ca = check("--tls-certs", &dir.join("ca.pem"))?;
            let cert = check("--tls-certs", &dir.join(format!("{id}.pem")))?;
            let key = check("--tls-certs", &dir.join(format!("{id}-key.pem")))?;
            insert(config, "transport/link/tls/root_ca_certificate", &ca)?;
            insert(config, "transport/link/tls/listen_certificate", &cert)?;
            insert(config, "transport/link/tls/listen_private_key", &key)?;
            insert(config, "transport/link/tls/connect_certificate", &cert)?;
            insert(config, "transport/link/tls/connect_private_key", &key)?;
            insert(config, "transport/link/tls/enable_mtls", "true")?;
        }
        if let Some(file) = &self.password_file {
            check("--password-file", file)?;
            let text = std::fs::read_to_string(file).map_err(|e| SessionError::SecurityFile {
                flag: "--password-file",
                path: file.display().to_string(),
                message: e.to_string(),
            })?;
            let password = text.lines().next().unwrap_or_default().trim();
            if password.is_empty() {
                return Err(SessionError::SecurityFile {
                    flag: "--password-file",
                    path: file.display().to_string(),
                    message: "the first line is empty".into(),
                });
            }
            let user = self.identity.as_deref().unwrap_or_default();
            insert(config, "transport/auth/usrpwd/user", &serde_json::to_string(user).expect("string"))?;
            insert(
                config,
                "transport/auth/usrpwd/password",
                &serde_json::to_string(password).expect("string"),
            )?;
        }
        if let Some(file) = &self.users_file {
            let path = check("--users-file", file)?;
            insert(config, "transport/auth/usrpwd/dictionary_file", &path)?;
        }
        Ok(())
    }
}

fn insert(c: &mut zenoh::Config, key: &str, value: &str) -> Result<(), SessionError> {
    c.insert_json5(key, value)
        .map_err(|e| SessionError::ConfigKey { key: key.to_string(), message: e.to_string() })
}

fn check_endpoint(e: &str) -> Result<(), SessionError> {
    let (proto, addr) = e.split_once('/').ok_or_else(|| SessionError::BadEndpoint(e.to_string()))?;
    let addr = addr.split('#').next().unwrap_or_default();
    let ok_proto = matches!(proto, "tcp" | "tls" | "udp" | "quic");
    let ok_addr = addr.rsplit_once(':').is_some_and(|(h, p)| !h.is_empty() && p.parse::<u16>().is_ok());
    if ok_proto && ok_addr {
        Ok(())
    } else {
        Err(SessionError::BadEndpoint(e.to_string()))
    }
}

/// A free TCP port on 127.0.0.1 (bound and released; good enough for tests and the launcher).
pub fn free_loopback_port() -> std::io::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        net: ConnectArgs,
    }

    #[test]
    fn flags_round_trip_through_to_args() {
        let a = ConnectArgs {
            connect: vec!["tcp/127.0.0.1:7447".into()],
            mode: Some(Mode::Client),
            prefix: "lab/x".into(),
            mcap: Some("/tmp/x.mcap".into()),
            no_shared_memory: true,
            ..Default::default()
        };
        let mut argv = vec!["bin".to_string()];
        argv.extend(a.to_args());
        assert_eq!(Cli::parse_from(argv).net, a);
    }

    #[test]
    fn bad_flags_are_named() {
        let e = Cli::try_parse_from(["bin", "--mode", "mesh"]).err().expect("mesh is no mode").to_string();
        assert!(
            e.contains("invalid value 'mesh' for '--mode <MODE>'") && e.contains("peer, client, router"),
            "{e}"
        );
        for bad in ["127.0.0.1:7447", "tcp/127.0.0.1", "tcp/:80", "http/x:1", "tcp/h:99999"] {
            let a = ConnectArgs::connecting(bad);
            assert!(matches!(a.zenoh_config(), Err(SessionError::BadEndpoint(e)) if e == bad), "{bad}");
        }
        let a = ConnectArgs { prefix: "a/*".into(), ..Default::default() };
        assert!(matches!(a.key_space(), Err(SessionError::BadPrefix(_))));
        let a = ConnectArgs { config: Some("/nonexistent/zenoh.json5".into()), ..Default::default() };
        assert!(matches!(a.zenoh_config(), Err(SessionError::ConfigFile { .. })));
    }

    #[test]
    fn default_config_is_peer_without_scouting() {
        let c = ConnectArgs::listening("tcp/127.0.0.1:7447").zenoh_config().unwrap();
        let json = format!("{c}");
        assert!(json.contains("\"peer\""), "{json}");
        assert!(json.contains("tcp/127.0.0.1:7447"), "{json}");
    }

    /// The default config and every committed one give each link room for a whole policy push.
    #[test]
    fn every_config_queues_a_whole_policy_push_per_link() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../zenoh");
        let mut configs = vec![("default".to_string(), ConnectArgs::default().zenoh_config().unwrap())];
        for name in ["router.json5", "client.json5", "peer.json5"] {
            let a = ConnectArgs { config: Some(root.join(name)), ..Default::default() };
            configs.push((name.to_string(), a.zenoh_config().unwrap_or_else(|e| panic!("{name}: {e}"))));
        }
        for (name, c) in configs {
            let size = c.get_json("transport/link/tx/queue/size/data").unwrap();
            assert_eq!(size, "16", "{name}");
            // The other priorities keep Zenoh's default.
            assert_eq!(c.get_json("transport/link/tx/queue/size/control").unwrap(), "2", "{name}");
            // Same-host peers may receive the learner's pushes through shared memory; nothing
            // is copied into shared memory implicitly (every receiver would map every sender's
            // pool).
            assert_eq!(c.get_json("transport/shared_memory/enabled").unwrap(), "true", "{name}");
            assert_eq!(
                c.get_json("transport/shared_memory/transport_optimization/enabled").unwrap(),
                "false",
                "{name}"
            );
        }
    }

    /// `--no-shared-memory` switches shared memory off, over a config file's setting too.
    #[test]
    fn no_shared_memory_overrides_the_file() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../zenoh");
        for config in [None, Some(root.join("peer.json5"))] {
            let a = ConnectArgs { config, no_shared_memory: true, ..Default::default() };
            let c = a.zenoh_config().unwrap();
            assert_eq!(c.get_json("transport/shared_memory/enabled").unwrap(), "false");
        }
    }
}
