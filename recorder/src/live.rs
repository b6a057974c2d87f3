//! `reach-rec --live`: the recording's channels served over the Foxglove
//! WebSocket protocol while they are written, so the Foxglove app's *Open
//! connection* shows the cell live with the same layout as a recording.
//!
//! The WebSocket server runs on its own tokio runtime inside reach-rec
//! (threads of this process, far from reachd's loop). Logging a message
//! only queues it per connected viewer: a slow or vanished viewer loses
//! messages from its own queue and never slows the recorder.

use foxglove::{ChannelBuilder, Context, PartialMetadata, RawChannel, Schema};
use std::net::SocketAddr;
use std::sync::Arc;

/// Messages queued per viewer before the oldest are dropped for it.
pub const VIEWER_BACKLOG: usize = 4096;

/// The live server and its channels, indexed by the MCAP channel id they mirror.
pub struct Live {
    context: Arc<Context>,
    handle: Option<foxglove::WebSocketServerHandle>,
    by_channel_id: Vec<Option<Arc<RawChannel>>>,
    address: SocketAddr,
}

impl std::fmt::Debug for Live {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Live")
            .field("address", &self.address)
            .finish_non_exhaustive()
    }
}

impl Live {
    /// Starts serving on `address` (`host:port`; port 0 picks a free one).
    ///
    /// # Errors
    /// When the address is malformed or cannot be bound.
    pub fn start(address: &str) -> anyhow::Result<Self> {
        let (host, port) = address
            .rsplit_once(':')
            .and_then(|(h, p)| p.parse::<u16>().ok().map(|p| (h.to_string(), p)))
            .ok_or_else(|| anyhow::anyhow!("--live `{address}`: expected HOST:PORT"))?;
        let context = Context::new();
        let handle = foxglove::WebSocketServer::new()
            .name("reach-rec")
            .bind(host.clone(), port)
            .message_backlog_size(VIEWER_BACKLOG)
            .context(&context)
            .start_blocking()
            .map_err(|e| anyhow::anyhow!("--live {address}: {e}"))?;
        let address = format!("{host}:{}", handle.port())
            .parse()
            .unwrap_or_else(|_| SocketAddr::from(([127, 0, 0, 1], handle.port())));
        Ok(Self {
            context,
            handle: Some(handle),
            by_channel_id: Vec::new(),
            address,
        })
    }

    /// Where viewers connect.
    #[must_use]
    pub const fn address(&self) -> SocketAddr {
        self.address
    }

    /// Mirrors MCAP channel `id` (topic, encoding, schema) live; a channel
    /// already mirrored under that topic is reused (a rotated file).
    ///
    /// # Errors
    /// When the channel cannot be created.
    pub fn mirror(
        &mut self,
        id: u16,
        topic: &str,
        message_encoding: &str,
        schema: Schema,
    ) -> anyhow::Result<()> {
        let existing = self
            .by_channel_id
            .iter()
            .flatten()
            .find(|c| c.topic() == topic)
            .cloned();
        let channel = match existing {
            Some(c) => c,
            None => ChannelBuilder::new(topic)
                .message_encoding(message_encoding)
                .schema(schema)
                .context(&self.context)
                .build_raw()
                .map_err(|e| anyhow::anyhow!("live channel {topic}: {e}"))?,
        };
        let i = usize::from(id);
        if self.by_channel_id.len() <= i {
            self.by_channel_id.resize(i + 1, None);
        }
        self.by_channel_id[i] = Some(channel);
        Ok(())
    }

    /// Queues one message of MCAP channel `id` for every viewer subscribed to it.
    pub fn log(&self, id: u16, data: &[u8], log_ns: u64) {
        if let Some(Some(c)) = self.by_channel_id.get(usize::from(id))
            && c.has_sinks()
        {
            c.log_with_meta(
                data,
                PartialMetadata {
                    log_time: Some(log_ns),
                },
            );
        }
    }
}

impl Drop for Live {
    fn drop(&mut self) {
        if let Some(h) = self.handle.take() {
            let _ = h.stop();
        }
    }
}
