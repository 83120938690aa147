//! What the launcher knows of a run's failures while it records: the role that failed first
//! (its line kept), and the moment the launcher first knew the run was broken.

use super::peers::{Culprit, Peers};
use std::cell::{Cell, RefCell};

pub(super) struct Watch {
    peers: RefCell<Peers>,
    culprit: RefCell<Option<Culprit>>,
    noticed: Cell<Option<u64>>,
}

impl Watch {
    pub(super) fn new(peers: Peers) -> Watch {
        Watch {
            peers: RefCell::new(peers),
            culprit: RefCell::new(None),
            noticed: Cell::new(None),
        }
    }

    pub(super) fn peers(&self) -> std::cell::Ref<'_, Peers> {
        self.peers.borrow()
    }

    fn notice(&self) {
        let first = self
            .noticed
            .get()
            .or(Some(rodloop_runtime::process::monotonic_ns()));
        self.noticed.set(first);
    }

    /// Why the run must stop, if the launcher was interrupted.
    fn interrupted(&self) -> Option<String> {
        rodloop_runtime::process::terminated().then(|| {
            self.notice();
            "the run was interrupted (SIGINT or SIGTERM)".to_string()
        })
    }

    /// Why the run must stop, if it must: the launcher was interrupted, or a role has failed
    /// (the first one found is kept as the culprit). A wait asks this between its slices.
    pub(super) fn broken(&self) -> Option<String> {
        if let Some(why) = self.interrupted() {
            return Some(why);
        }
        let c = self.peers.borrow_mut().culprit()?;
        self.notice();
        let line = c.line.clone();
        *self.culprit.borrow_mut() = Some(c);
        Some(line)
    }

    /// The peers, the role that failed (if one did) and when the launcher first knew.
    pub(super) fn into_parts(self) -> (Peers, Option<Culprit>, Option<u64>) {
        (
            self.peers.into_inner(),
            self.culprit.into_inner(),
            self.noticed.get(),
        )
    }
}
