//! The crate's error types. [`ServeError`] is for starting the server (checkpoint, config,
//! socket); [`RequestError`] is for one request and is what a client reads: its `Display`
//! is sent verbatim in the websocket text frame or the `/act` JSON body, so every message
//! names the observation key and says what was expected and what was found.

use std::path::PathBuf;

/// Failures while building or running the server.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("checkpoint {}: {source}", dir.display())]
    Checkpoint {
        dir: PathBuf,
        // Boxed: these sources are large and ServeError is returned on every setup path.
        #[source]
        source: Box<avavla_model::ModelError>,
    },
    #[error("dataset statistics {}: {source}", path.display())]
    Statistics {
        path: PathBuf,
        #[source]
        source: Box<avavla_data::DataError>,
    },
    #[error("invalid server configuration: {0}")]
    Config(String),
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        addr: String,
        #[source]
        source: std::io::Error,
    },
    #[error("server failed: {0}")]
    Io(#[from] std::io::Error),
}

/// Why one request failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RequestError {
    /// The bytes are not a decodable document (msgpack / JSON / numpy array framing).
    #[error("{0}")]
    Decode(String),
    /// A key is missing or holds the wrong type, dtype, shape or non-finite values.
    #[error("{0}")]
    Observation(String),
    #[error("frame too large: {size} bytes, the limit is {limit} bytes (--max-frame-bytes)")]
    FrameTooLarge { size: usize, limit: usize },
    #[error("expected a binary msgpack frame, got a text frame")]
    TextFrame,
    /// The batching queue stayed full for the whole enqueue timeout.
    #[error("server busy: the request queue stayed full for {waited_ms} ms; try again later")]
    Busy { waited_ms: u64 },
    /// The model rejected or failed on an observation that passed preprocessing.
    #[error("model error: {0}")]
    Model(String),
    #[error("server is shutting down")]
    ShuttingDown,
}

impl RequestError {
    /// The `kind` label of the error counter in `/metrics`.
    pub fn kind(&self) -> &'static str {
        match self {
            RequestError::Decode(_) => "decode",
            RequestError::Observation(_) => "observation",
            RequestError::FrameTooLarge { .. } => "frame_too_large",
            RequestError::TextFrame => "text_frame",
            RequestError::Busy { .. } => "busy",
            RequestError::Model(_) => "model",
            RequestError::ShuttingDown => "shutting_down",
        }
    }

    /// True for errors the client caused (HTTP 400), false for the server's (503 / 500).
    pub fn is_client_error(&self) -> bool {
        matches!(
            self,
            RequestError::Decode(_)
                | RequestError::Observation(_)
                | RequestError::FrameTooLarge { .. }
                | RequestError::TextFrame
        )
    }
}

impl From<crate::protocol::ProtocolError> for RequestError {
    fn from(e: crate::protocol::ProtocolError) -> Self {
        RequestError::Decode(e.0)
    }
}
