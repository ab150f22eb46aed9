//! The after epoch's core points as the registration moves them, shared by the compare
//! stage's workers.
//!
//! Sits inside [`super::compare_store`]: comparing a tile warps its own buffered after points
//! and, for the far occlusion test, the points of its neighbours' cores within reach
//! ([`super::far_occluders`]). Without sharing, each after point was warped about four times
//! (once as a core point, about once as a buffer copy, about twice in neighbours' rings). A
//! tile's core is warped here once, by the tile's own blended field, and every tile of its
//! neighbourhood reads it from this cache: the same bits as warping it again, since a core
//! point within reach of a neighbour is moved by the same warps, summed in the same order,
//! whichever of the two fields moves it (see [`super::far_occluders`]). So a hit and a miss
//! give the same result, and the outputs do not depend on the order the workers run in.
//!
//! Bounded: each entry knows how many of the stage's tiles still need it and is dropped when
//! the last one is done; past `cap_bytes` the least recently used entries go first (a later
//! need warps the core again).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use crate::tiling::TileId;

/// Bytes an entry holds a point (one `[f64; 3]`).
pub(crate) const BYTES_PER_POINT: u64 = 24;

/// Warped after-epoch core positions by tile; see the module docs.
pub(crate) struct WarpedCores {
    cap_bytes: u64,
    inner: Mutex<Inner>,
}

/// What a cache did over a stage (logged).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub(crate) struct CacheCounts {
    /// Cores warped (misses).
    pub computed: u64,
    /// Cores read from the cache (hits).
    pub reused: u64,
    /// The most bytes held at once.
    pub peak_bytes: u64,
}

#[derive(Default)]
struct Inner {
    entries: HashMap<TileId, Entry>,
    /// Per tile, how many tiles of the stage still need its core (those whose neighbourhood
    /// holds it and that are not done).
    users: HashMap<TileId, u32>,
    bytes: u64,
    clock: u64,
    counts: CacheCounts,
}

struct Entry {
    xyz: Arc<Vec<[f64; 3]>>,
    last_use: u64,
}

impl WarpedCores {
    /// A cache of at most `cap_bytes` for the stage's tiles; `neighbourhood(t)` lists the
    /// tiles whose cores tile `t`'s comparison reads (itself included).
    pub(crate) fn new<I: IntoIterator<Item = TileId>>(
        cap_bytes: u64,
        tiles: &[TileId],
        neighbourhood: impl Fn(TileId) -> I,
    ) -> Self {
        let mut users: HashMap<TileId, u32> = HashMap::new();
        for &t in tiles {
            for n in neighbourhood(t) {
                *users.entry(n).or_default() += 1;
            }
        }
        WarpedCores {
            cap_bytes,
            inner: Mutex::new(Inner {
                users,
                ..Inner::default()
            }),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // A worker that panicked while holding the lock left the map consistent (every
        // update below is a single insert or remove): go on with it.
        self.inner
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Tile `id`'s warped core: the cached one, or `compute()`'s (run without the lock; two
    /// workers may both compute it, with the same result), cached while it fits and some tile
    /// still needs it.
    pub(crate) fn get_or_compute<E>(
        &self,
        id: TileId,
        compute: impl FnOnce() -> Result<Vec<[f64; 3]>, E>,
    ) -> Result<Arc<Vec<[f64; 3]>>, E> {
        {
            let mut inner = self.lock();
            inner.clock += 1;
            let now = inner.clock;
            if let Some(e) = inner.entries.get_mut(&id) {
                e.last_use = now;
                let xyz = Arc::clone(&e.xyz);
                inner.counts.reused += 1;
                return Ok(xyz);
            }
        }
        let xyz = Arc::new(compute()?);
        let size_bytes = xyz.len() as u64 * BYTES_PER_POINT;
        let mut inner = self.lock();
        inner.counts.computed += 1;
        if inner.entries.contains_key(&id) || !inner.would_keep(id, size_bytes, self.cap_bytes) {
            return Ok(xyz);
        }
        while inner.bytes.saturating_add(size_bytes) > self.cap_bytes {
            let Some(oldest) = inner
                .entries
                .iter()
                .min_by_key(|(t, e)| (e.last_use, **t))
                .map(|(t, _)| *t)
            else {
                break;
            };
            inner.remove(oldest);
        }
        inner.clock += 1;
        let last_use = inner.clock;
        inner.bytes += size_bytes;
        inner.counts.peak_bytes = inner.counts.peak_bytes.max(inner.bytes);
        inner.entries.insert(
            id,
            Entry {
                xyz: Arc::clone(&xyz),
                last_use,
            },
        );
        Ok(xyz)
    }

    /// Whether tile `id`'s core of `points` points is cached, or would be if computed now.
    pub(crate) fn keeps(&self, id: TileId, points: u64) -> bool {
        let inner = self.lock();
        inner.entries.contains_key(&id)
            || inner.would_keep(id, points.saturating_mul(BYTES_PER_POINT), self.cap_bytes)
    }

    /// Tile `t` of the stage is done (compared, or its result reused): the cores of
    /// `neighbourhood` (its own included) have one user fewer, and those no tile needs any
    /// more are dropped.
    pub(crate) fn done(&self, neighbourhood: impl IntoIterator<Item = TileId>) {
        let mut inner = self.lock();
        for n in neighbourhood {
            let left = match inner.users.get_mut(&n) {
                Some(u) => {
                    *u = u.saturating_sub(1);
                    *u
                }
                None => continue,
            };
            if left == 0 {
                inner.users.remove(&n);
                inner.remove(n);
            }
        }
    }

    /// What the cache did so far.
    pub(crate) fn counts(&self) -> CacheCounts {
        self.lock().counts
    }

    /// Bytes held now (tests).
    #[cfg(test)]
    fn bytes(&self) -> u64 {
        self.lock().bytes
    }
}

impl Inner {
    /// Whether a core of `size_bytes` for tile `id` is worth keeping under `cap_bytes`: some
    /// tile still needs it and it fits at all.
    fn would_keep(&self, id: TileId, size_bytes: u64, cap_bytes: u64) -> bool {
        self.users.get(&id).is_some_and(|&u| u > 0) && size_bytes <= cap_bytes
    }

    fn remove(&mut self, id: TileId) {
        if let Some(e) = self.entries.remove(&id) {
            self.bytes -= e.xyz.len() as u64 * BYTES_PER_POINT;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(ix: i32) -> TileId {
        TileId { ix, iy: 0 }
    }

    fn around(id: TileId) -> Vec<TileId> {
        (-1..=1).map(|d| t(id.ix + d)).collect()
    }

    #[test]
    fn a_core_is_computed_once_while_its_users_last_and_dropped_after_the_last() {
        let tiles = [t(0), t(1), t(2)];
        let cache = WarpedCores::new(1 << 20, &tiles, around);
        let calls = std::cell::Cell::new(0);
        let get = |id| {
            cache
                .get_or_compute(id, || -> Result<_, ()> {
                    calls.set(calls.get() + 1);
                    Ok(vec![[f64::from(id.ix); 3]; 10])
                })
                .unwrap()
        };
        assert_eq!(get(t(1))[0], [1.0; 3]);
        assert_eq!(get(t(1))[0], [1.0; 3]);
        assert_eq!(calls.get(), 1);
        assert_eq!(cache.bytes(), 240);
        assert!(cache.keeps(t(1), 10) && cache.keeps(t(2), 10));
        assert!(!cache.keeps(t(2), 1 << 20) && !cache.keeps(t(9), 10));
        // Tile 1's core is needed by tiles 0, 1 and 2.
        cache.done(around(t(0)));
        cache.done(around(t(1)));
        assert_eq!(cache.bytes(), 240);
        cache.done(around(t(2)));
        assert_eq!(cache.bytes(), 0);
        // Needed by no tile any more: computed, given, not kept.
        assert!(!cache.keeps(t(1), 10));
        get(t(1));
        get(t(1));
        assert_eq!(calls.get(), 3);
        assert_eq!(cache.bytes(), 0);
        let counts = cache.counts();
        assert_eq!(
            (counts.computed, counts.reused, counts.peak_bytes),
            (3, 1, 240)
        );
    }

    #[test]
    fn past_its_cap_the_least_recently_used_core_goes() {
        let tiles: Vec<TileId> = (0..4).map(t).collect();
        // Room for two entries of 10 points.
        let cache = WarpedCores::new(500, &tiles, around);
        let calls = std::cell::Cell::new(0);
        let get = |id: TileId| {
            cache
                .get_or_compute(id, || -> Result<_, ()> {
                    calls.set(calls.get() + 1);
                    Ok(vec![[0.0; 3]; 10])
                })
                .unwrap();
        };
        get(t(0));
        get(t(1));
        get(t(0)); // 1 is now the least recently used
        get(t(2)); // evicts 1
        assert_eq!(calls.get(), 3);
        assert_eq!(cache.bytes(), 480);
        get(t(0));
        assert_eq!(calls.get(), 3);
        get(t(1));
        assert_eq!(calls.get(), 4);
        // A core larger than the cap is given and not kept.
        let big = WarpedCores::new(100, &tiles, around);
        let v = big
            .get_or_compute(t(0), || -> Result<_, ()> { Ok(vec![[0.0; 3]; 10]) })
            .unwrap();
        assert_eq!(v.len(), 10);
        assert_eq!(big.bytes(), 0);
        // An error is passed on and nothing is kept.
        assert!(big.get_or_compute(t(1), || Err::<Vec<_>, _>(7)).is_err());
        assert_eq!((big.bytes(), big.counts().computed), (0, 1));
    }
}
