//! Where a recording goes: a live viewer (spawned, connected to, or served for browsers) and/or an
//! `.rrd` file, at the same time.

use std::os::unix::process::CommandExt;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};

use rerun::external::re_uri::RedapUri;

/// The live part of the output.
#[derive(Debug, Clone, PartialEq)]
pub enum Live {
    /// No live viewer (a file only).
    None,
    /// Start the installed viewer (`rerun` on `PATH`) and stream to it.
    Spawn,
    /// Stream over gRPC to a viewer elsewhere, e.g. `rerun+http://10.0.0.5:9876/proxy`.
    Connect(String),
    /// Serve the recording: the installed `rerun --serve-web` hosts a gRPC server on `grpc_port`
    /// (native viewers: `rerun --connect rerun+http://HOST:PORT/proxy`) and the web viewer on
    /// `web_port` (browsers).
    Serve { grpc_port: u16, web_port: u16 },
}

/// Destinations of a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    pub live: Live,
    /// Also write an `.rrd` file.
    pub save: Option<PathBuf>,
    /// The viewer executable for [`Live::Spawn`] and [`Live::Serve`] (default `rerun` on `PATH`).
    pub rerun_exe: String,
}

/// Backwards-compatible single destination (used by the smoke test).
#[derive(Debug, Clone, PartialEq)]
pub enum Sink {
    File(PathBuf),
    Connect(String),
    Spawn,
}

/// Why a recording's destination could not be opened, or the viewer is not the SDK's version.
#[derive(Debug, thiserror::Error)]
pub enum SinkError {
    /// The destination or the viewer (the message names which and why).
    #[error("{0}")]
    Setup(String),
    #[error(transparent)]
    Rerun(#[from] rerun::RecordingStreamError),
}

/// Returns `Err(SinkError::Setup(format!(…)))` unless `$cond` holds.
macro_rules! ensure {
    ($cond:expr, $($fmt:tt)+) => {
        let holds: bool = $cond;
        if !holds {
            return Err(SinkError::Setup(format!($($fmt)+)));
        }
    };
}

/// Opens a recording with application id `app_id` to one destination.
pub fn open_recording(app_id: &'static str, sink: &Sink) -> Result<rerun::RecordingStream, SinkError> {
    let out = match sink {
        Sink::File(p) => Output { live: Live::None, save: Some(p.clone()), rerun_exe: "rerun".into() },
        Sink::Connect(url) => {
            Output { live: Live::Connect(url.clone()), save: None, rerun_exe: "rerun".into() }
        }
        Sink::Spawn => Output { live: Live::Spawn, save: None, rerun_exe: "rerun".into() },
    };
    Ok(open(app_id, &out, None)?.0)
}

/// The installed viewer's version (`rerun --version`, first token that parses as a version).
pub fn viewer_version(rerun_exe: &str) -> Result<String, SinkError> {
    let out = Command::new(rerun_exe)
        .arg("--version")
        .output()
        .map_err(|e| SinkError::Setup(format!("running `{rerun_exe} --version`: {e} (is the Rerun viewer installed? scripts/setup.sh installs it)")))?;
    ensure!(out.status.success(), "`{rerun_exe} --version` failed: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    text.split_whitespace()
        .find(|t| t.split('.').count() == 3 && t.split('.').all(|p| p.parse::<u32>().is_ok()))
        .map(str::to_owned)
        .ok_or_else(|| SinkError::Setup(format!("no version in `{rerun_exe} --version` output: {text}")))
}

/// The SDK's version (the `rerun` crate this binary was built with).
pub fn sdk_version() -> String {
    rerun::build_info().version.to_string()
}

/// Fails with a clear message unless the installed viewer has the SDK's version.
pub fn check_viewer_version(rerun_exe: &str) -> Result<String, SinkError> {
    let (viewer, sdk) = (viewer_version(rerun_exe)?, sdk_version());
    ensure!(
        viewer == sdk,
        "the Rerun viewer `{rerun_exe}` is version {viewer} but this build's SDK is {sdk}; \
         install rerun-sdk=={sdk} (scripts/setup.sh does) or put the matching `rerun` first on PATH"
    );
    Ok(viewer)
}

fn grpc_sink(url: &str) -> Result<rerun::sink::GrpcSink, SinkError> {
    match url.parse::<RedapUri>() {
        Ok(RedapUri::Proxy(uri)) => Ok(rerun::sink::GrpcSink::new(uri)),
        Ok(_) => {
            Err(SinkError::Setup(format!("`{url}` is not a viewer proxy URL (rerun+http://HOST:PORT/proxy)")))
        }
        Err(e) => Err(SinkError::Setup(format!("viewer URL `{url}`: {e}"))),
    }
}

/// Opens a recording to `out` with `blueprint` as its active layout. Returns the stream and, for
/// [`Live::Serve`], the serving viewer process (kill it to stop serving).
pub fn open(
    app_id: &'static str,
    out: &Output,
    blueprint: Option<rerun::blueprint::Blueprint>,
) -> Result<(rerun::RecordingStream, Option<Child>), SinkError> {
    let mut builder = rerun::RecordingStreamBuilder::new(app_id);
    if let Some(b) = blueprint {
        builder = builder.with_blueprint(b);
    }
    let mut sinks: Vec<Box<dyn rerun::sink::LogSink>> = Vec::new();
    let mut server = None;
    match &out.live {
        Live::None => {}
        Live::Spawn => {
            let opts =
                rerun::SpawnOptions { executable_path: Some(out.rerun_exe.clone()), ..Default::default() };
            rerun::spawn(&opts).map_err(|e| SinkError::Setup(format!("starting the Rerun viewer: {e}")))?;
            sinks.push(Box::new(grpc_sink(&format!("rerun+http://127.0.0.1:{}/proxy", opts.port))?));
        }
        Live::Connect(url) => sinks.push(Box::new(grpc_sink(url)?)),
        Live::Serve { grpc_port, web_port } => {
            // Its own process group: the venv's `rerun` is a Python wrapper around the native
            // viewer, and stopping must reach both (see `stop_server`).
            let child = Command::new(&out.rerun_exe)
                .args([
                    "--serve-web",
                    "--port",
                    &grpc_port.to_string(),
                    "--web-viewer-port",
                    &web_port.to_string(),
                ])
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .process_group(0)
                .spawn()
                .map_err(|e| SinkError::Setup(format!("starting `rerun --serve-web`: {e}")))?;
            wait_for_port(*grpc_port)?;
            sinks.push(Box::new(grpc_sink(&format!("rerun+http://127.0.0.1:{grpc_port}/proxy"))?));
            server = Some(child);
        }
    }
    if let Some(path) = &out.save {
        let file = rerun::sink::FileSink::new(path.clone())
            .map_err(|e| SinkError::Setup(format!("recording file {}: {e}", path.display())))?;
        sinks.push(Box::new(file));
    }
    ensure!(!sinks.is_empty(), "no output: give --save FILE and/or --spawn / --connect URL / --serve");
    Ok((builder.set_sinks(sinks)?, server))
}

fn wait_for_port(port: u16) -> Result<(), SinkError> {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        ensure!(std::time::Instant::now() < deadline, "`rerun --serve-web` did not open port {port} in 20 s");
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    Ok(())
}

/// Stops a viewer started for [`Live::Serve`]: SIGTERM to its process group, then SIGKILL to
/// whatever of the group is left once the wrapper is gone (or after 5 s).
pub fn stop_server(child: &mut Child) {
    let group = -(child.id() as i32);
    // SAFETY: kill(2) on the process group this process created; failure (already gone) is
    // harmless.
    unsafe {
        libc::kill(group, libc::SIGTERM);
    }
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    while std::time::Instant::now() < deadline && !matches!(child.try_wait(), Ok(Some(_))) {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    // SAFETY: as above.
    unsafe {
        libc::kill(group, libc::SIGKILL);
    }
    let _ = child.wait();
}
