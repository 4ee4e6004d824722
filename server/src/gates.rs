//! Exclusion the shared state hands out: one holder at a time per name (a recording built once
//! per version), and the gate between blob commits and the orphan sweep. A leaf: it knows
//! nothing of what it guards.

use std::collections::HashMap;
use std::sync::{Arc, Weak};

/// One holder at a time per name: a gate per name, kept only while someone holds or awaits it.
#[derive(Debug, Default, Clone)]
pub struct NamedGates(Arc<std::sync::Mutex<HashMap<String, Weak<tokio::sync::Mutex<()>>>>>);

impl NamedGates {
    /// The gate of one name (shared by everyone asking for it now).
    pub fn gate(&self, name: &str) -> Arc<tokio::sync::Mutex<()>> {
        let mut gates = self
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        // Gates nobody holds any more go, so the map stays as small as the work under way.
        gates.retain(|_, g| g.strong_count() > 0);
        if let Some(gate) = gates.get(name).and_then(Weak::upgrade) {
            return gate;
        }
        let gate = Arc::new(tokio::sync::Mutex::new(()));
        gates.insert(name.to_owned(), Arc::downgrade(&gate));
        gate
    }
}

/// Blob commits hold this shared; the orphan sweep holds it exclusively while it decides and
/// removes, so a blob is never judged orphaned between its commit and its row.
#[derive(Debug, Clone, Default)]
pub struct CommitGate(Arc<tokio::sync::RwLock<()>>);

impl CommitGate {
    /// Held across a blob's commit and its row.
    pub async fn commit(&self) -> tokio::sync::RwLockReadGuard<'_, ()> {
        self.0.read().await
    }

    /// Held by the sweep while it judges and removes one shard.
    pub async fn exclusive(&self) -> tokio::sync::RwLockWriteGuard<'_, ()> {
        self.0.write().await
    }
}
