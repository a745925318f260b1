//! Several hosts on one machine: Linux network namespaces made by the test itself.
//!
//! [`TestNet::new`] makes one namespace per host plus one for the router host. The router host
//! holds a bridge with [`ROUTER_ADDR`]; every other host gets a veth pair whose far end is a port
//! of that bridge and whose near end (`eth0`) has `10.213.0.<2 + i>/24`. The subnet exists only
//! inside these namespaces: nothing the tests send reaches the machine's own interfaces.
//! [`TestNet::cut`] / [`TestNet::restore`] take one host's bridge port down and up (a pulled
//! cable: no RST, the peers find out by their Zenoh lease). Dropping the `TestNet` deletes the
//! namespaces, which takes their interfaces with them.
//!
//! Needs root (CAP_SYS_ADMIN, CAP_NET_ADMIN) and `ip` from iproute2.

use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};

/// The router host's address on the test subnet.
pub const ROUTER_ADDR: &str = "10.213.0.1";

/// One host of a [`TestNet`].
#[derive(Debug, Clone)]
pub struct Host {
    /// The host's name in the test (`learner`, `a0`, …).
    pub name: String,
    /// Its network namespace.
    pub netns: String,
    /// Its address on the test subnet.
    pub addr: String,
    /// Its port on the router host's bridge (`None` for the router host itself).
    bridge_port: Option<String>,
}

/// Namespaces wired as a star around the router host (see the module docs).
#[derive(Debug)]
pub struct TestNet {
    pub router: Host,
    pub hosts: Vec<Host>,
}

static NEXT: AtomicU32 = AtomicU32::new(0);

/// Runs `ip ARGS`; the error names the command and what `ip` printed.
fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("running `ip {}`: {e} (is iproute2 installed?)", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("`ip {}` failed: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()))
    }
}

impl TestNet {
    /// A router host `router` and the hosts `hosts`, each in a new namespace named
    /// `kgrl-<pid>-<n>-<host>`. Fails with the `ip` command that failed (not root, no iproute2).
    pub fn new(router: &str, hosts: &[&str]) -> Result<Self, String> {
        let tag = format!("kgrl-{}-{}", std::process::id(), NEXT.fetch_add(1, Ordering::Relaxed));
        let mut net = TestNet {
            router: Host {
                name: router.to_string(),
                netns: format!("{tag}-{router}"),
                addr: ROUTER_ADDR.to_string(),
                bridge_port: None,
            },
            hosts: Vec::new(),
        };
        // From here on, Drop removes whatever was made.
        let r = net.router.netns.clone();
        ip(&["netns", "add", &r])?;
        ip(&["-n", &r, "link", "set", "lo", "up"])?;
        ip(&["-n", &r, "link", "add", "br0", "type", "bridge", "forward_delay", "0"])?;
        ip(&["-n", &r, "addr", "add", &format!("{ROUTER_ADDR}/24"), "dev", "br0"])?;
        ip(&["-n", &r, "link", "set", "br0", "up"])?;
        for (i, name) in hosts.iter().enumerate() {
            let host = Host {
                name: name.to_string(),
                netns: format!("{tag}-{name}"),
                addr: format!("10.213.0.{}", 2 + i),
                bridge_port: Some(format!("port{i}")),
            };
            ip(&["netns", "add", &host.netns])?;
            net.hosts.push(host.clone());
            let port = host.bridge_port.as_deref().expect("a host's bridge port");
            ip(&[
                "link",
                "add",
                "eth0",
                "netns",
                &host.netns,
                "type",
                "veth",
                "peer",
                "name",
                port,
                "netns",
                &r,
            ])?;
            ip(&["-n", &r, "link", "set", port, "master", "br0"])?;
            ip(&["-n", &r, "link", "set", port, "up"])?;
            ip(&["-n", &host.netns, "link", "set", "lo", "up"])?;
            ip(&["-n", &host.netns, "addr", "add", &format!("{}/24", host.addr), "dev", "eth0"])?;
            ip(&["-n", &host.netns, "link", "set", "eth0", "up"])?;
        }
        Ok(net)
    }

    /// The host called `name` (the router host included).
    pub fn host(&self, name: &str) -> &Host {
        std::iter::once(&self.router)
            .chain(&self.hosts)
            .find(|h| h.name == name)
            .unwrap_or_else(|| panic!("no host `{name}` in the test network"))
    }

    /// `program` to be run on host `name` (`ip netns exec <netns> program`; `ip` execs it, so the
    /// child's pid is the program's and signals reach it).
    pub fn command(&self, name: &str, program: &Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.host(name).netns]).arg(program);
        c
    }

    /// Applies a sysctl file (`key = value` lines, `#` comments) to every host's namespace, as
    /// `sysctl --system` would on real hosts. Only per-namespace keys (`net.*`) make sense.
    pub fn apply_sysctl_file(&self, path: &Path) -> Result<(), String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("reading {}: {e}", path.display()))?;
        for line in text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')) {
            let (key, value) = line
                .split_once('=')
                .ok_or_else(|| format!("{}: `{line}` is not `key = value`", path.display()))?;
            let setting = format!("{}={}", key.trim(), value.trim());
            for h in std::iter::once(&self.router).chain(&self.hosts) {
                ip(&["netns", "exec", &h.netns, "sysctl", "-q", "-w", &setting])?;
            }
        }
        Ok(())
    }

    /// Pulls host `name`'s cable: its bridge port goes down.
    pub fn cut(&self, name: &str) -> Result<(), String> {
        self.set_port(name, "down")
    }

    /// Plugs host `name`'s cable back in.
    pub fn restore(&self, name: &str) -> Result<(), String> {
        self.set_port(name, "up")
    }

    fn set_port(&self, name: &str, state: &str) -> Result<(), String> {
        let port = self.host(name).bridge_port.as_deref().ok_or("the router host has no cable to cut")?;
        ip(&["-n", &self.router.netns, "link", "set", port, state])
    }
}

impl Drop for TestNet {
    fn drop(&mut self) {
        for h in self.hosts.iter().chain(std::iter::once(&self.router)) {
            let _ = ip(&["netns", "del", &h.netns]);
        }
    }
}
