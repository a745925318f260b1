//! Where a recording goes.

use std::path::PathBuf;

/// Destination of a recording.
#[derive(Debug, Clone, PartialEq)]
pub enum Sink {
    /// Write an `.rrd` file.
    File(PathBuf),
    /// Stream over gRPC to a viewer, e.g. `rerun+http://127.0.0.1:9876/proxy`.
    Connect(String),
    /// Start the installed viewer (`rerun` on PATH) and stream to it.
    Spawn,
}

/// Opens a recording with application id `app_id`.
pub fn open_recording(app_id: &'static str, sink: &Sink) -> anyhow::Result<rerun::RecordingStream> {
    let builder = rerun::RecordingStreamBuilder::new(app_id);
    Ok(match sink {
        Sink::File(path) => builder.save(path)?,
        Sink::Connect(url) => builder.connect_grpc_opts(url.clone())?,
        Sink::Spawn => builder.spawn()?,
    })
}
