//! Which recurrent state a request continues: the episode convention of this server.
//!
//! AVA-VLA carries a recurrent state r from step to step, but neither wire protocol has a
//! notion of an episode (openpi's client `reset()` sends nothing). The convention:
//! - Websocket (openpi): one connection is one episode. A new connection always starts
//!   fresh (r = 0) and nothing is shared between connections. On the same connection an
//!   observation with `"reset": true`, or with an `"episode_id"` (str or int) different
//!   from the previous one, starts a new episode before that observation is stepped. An
//!   observation without `episode_id` continues the current episode.
//! - `POST /act` (OpenVLA-OFT): stateless, every request is a fresh episode, which is
//!   exactly OFT's behaviour, unless it carries an `"episode_id"`; then the server keeps one
//!   state per id ([`ActEpisodes`]): `"reset": true` restarts it, ids unused for the TTL are
//!   forgotten, and beyond the capacity the least recently used id is dropped (its next
//!   request starts fresh). Ids are global to the server, so clients should pick unique ones
//!   (for example a UUID per rollout). Requests for the same id are served one at a time.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use avavla_model::EpisodeState;

use crate::observation::{EpisodeControl, EpisodeId};

/// The episode of one websocket connection.
#[derive(Debug, Default)]
pub struct ConnectionEpisode {
    state: EpisodeState,
    id: Option<EpisodeId>,
    /// Steps taken in the current episode.
    pub steps: u64,
    /// Episodes started on this connection (the first one included once stepped).
    pub episodes: u64,
}

impl ConnectionEpisode {
    /// Applies the request's episode keys and returns the state to step from.
    pub fn begin_step(&mut self, ctl: &EpisodeControl) -> EpisodeState {
        let changed = match (&ctl.episode_id, &self.id) {
            (Some(new), Some(old)) => new != old,
            _ => false,
        };
        if ctl.reset || changed {
            self.state.reset();
            self.steps = 0;
        }
        if ctl.episode_id.is_some() {
            self.id.clone_from(&ctl.episode_id);
        }
        if self.steps == 0 {
            self.episodes += 1;
        }
        // A clone (tensors are reference counted): if the step fails the old state stays.
        self.state.clone()
    }

    pub fn end_step(&mut self, state: EpisodeState) {
        self.state = state;
        self.steps += 1;
    }
}

struct Slot {
    state: Arc<tokio::sync::Mutex<EpisodeState>>,
    last_used: Instant,
}

/// Recurrent states of `/act` episodes, bounded in number and age.
pub struct ActEpisodes {
    slots: Mutex<HashMap<EpisodeId, Slot>>,
    capacity: usize,
    ttl: Duration,
}

impl std::fmt::Debug for ActEpisodes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ActEpisodes")
            .field("len", &self.len())
            .field("capacity", &self.capacity)
            .field("ttl", &self.ttl)
            .finish()
    }
}

impl ActEpisodes {
    pub fn new(capacity: usize, ttl: Duration) -> Self {
        Self {
            slots: Mutex::default(),
            capacity: capacity.max(1),
            ttl,
        }
    }

    /// The state of `id`, created fresh when unknown. The caller locks it for the whole
    /// step, which serialises concurrent requests of one episode.
    pub fn get(&self, id: &EpisodeId) -> Arc<tokio::sync::Mutex<EpisodeState>> {
        let now = Instant::now();
        let mut slots = self.slots.lock().unwrap_or_else(|p| p.into_inner());
        // A linear sweep: capacity is small (default 1024) and this runs once per request.
        slots.retain(|_, s| now.duration_since(s.last_used) < self.ttl);
        if let Some(s) = slots.get_mut(id) {
            s.last_used = now;
            return s.state.clone();
        }
        if slots.len() >= self.capacity {
            if let Some(oldest) = slots
                .iter()
                .min_by_key(|(_, s)| s.last_used)
                .map(|(k, _)| k.clone())
            {
                tracing::debug!(episode = %oldest, "forgetting the least recently used /act episode");
                slots.remove(&oldest);
            }
        }
        let state = Arc::new(tokio::sync::Mutex::new(EpisodeState::default()));
        slots.insert(
            id.clone(),
            Slot {
                state: state.clone(),
                last_used: now,
            },
        );
        state
    }

    pub fn len(&self) -> usize {
        self.slots.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctl(reset: bool, id: Option<i128>) -> EpisodeControl {
        EpisodeControl {
            reset,
            episode_id: id.map(EpisodeId::Int),
        }
    }

    #[test]
    fn connection_episode_counts() {
        let mut e = ConnectionEpisode::default();
        for c in [
            ctl(false, Some(1)),
            ctl(false, None),
            ctl(false, Some(1)),
            ctl(false, Some(2)),
            ctl(true, None),
        ] {
            let s = e.begin_step(&c);
            e.end_step(s);
        }
        // Episode 1: three steps; id 2 starts episode 2; the reset starts episode 3.
        assert_eq!((e.episodes, e.steps), (3, 1));
    }

    #[test]
    fn act_episodes_lru_and_ttl() {
        let eps = ActEpisodes::new(2, Duration::from_secs(60));
        let a = eps.get(&EpisodeId::Int(1));
        eps.get(&EpisodeId::Int(2));
        assert!(Arc::ptr_eq(&a, &eps.get(&EpisodeId::Int(1))));
        eps.get(&EpisodeId::Int(3)); // evicts 2, the least recently used
        assert_eq!(eps.len(), 2);
        assert!(Arc::ptr_eq(&a, &eps.get(&EpisodeId::Int(1))));
        let short = ActEpisodes::new(8, Duration::ZERO);
        short.get(&EpisodeId::Str("x".into()));
        short.get(&EpisodeId::Str("y".into()));
        assert_eq!(short.len(), 1);
    }
}
