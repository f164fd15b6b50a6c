//! A fault hook for the panic-safety tests: an engine wrapper whose next `n` localizations (or
//! map listings) panic. It lives with the tests, so nothing in a deployment can construct it.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use sensloc::localizer::{LocalizeError, LocalizeResult};
use sensloc::sensor::ValidatedRequest;
use sensloc::server::{Engine, MapInfo, MapLoadFailure, Window};

/// Arms the fault hook of an engine made by [`inject_faults`].
#[derive(Clone, Default)]
pub struct FaultSwitch {
    panics_left: Arc<AtomicUsize>,
    listing_panics_left: Arc<AtomicUsize>,
}

impl FaultSwitch {
    /// The next `n` localizations panic inside the pipeline.
    pub fn panic_next(&self, n: usize) {
        self.panics_left.store(n, Ordering::SeqCst);
    }

    /// The next `n` map listings (`GET /v1/maps`, `ListMaps`) panic inside the async handler.
    pub fn panic_next_listing(&self, n: usize) {
        self.listing_panics_left.store(n, Ordering::SeqCst);
    }

    fn take(counter: &AtomicUsize) -> bool {
        counter.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1)).is_ok()
    }
}

pub struct FaultyEngine {
    inner: Arc<dyn Engine>,
    switch: FaultSwitch,
}

/// Wraps `engine` so that the switch can make localizations panic.
pub fn inject_faults(engine: Arc<dyn Engine>) -> (Arc<dyn Engine>, FaultSwitch) {
    let switch = FaultSwitch::default();
    (Arc::new(FaultyEngine { inner: engine, switch: switch.clone() }), switch)
}

impl Engine for FaultyEngine {
    fn localize(&self, image: &[u8], req: &ValidatedRequest, window: &mut Window, stateless: bool) -> Result<LocalizeResult, LocalizeError> {
        if FaultSwitch::take(&self.switch.panics_left) {
            panic!("injected fault: this request's pipeline panics (tests/common/faults.rs)");
        }
        self.inner.localize(image, req, window, stateless)
    }
    fn maps(&self) -> Vec<MapInfo> {
        if FaultSwitch::take(&self.switch.listing_panics_left) {
            panic!("injected fault: this map listing panics (tests/common/faults.rs)");
        }
        self.inner.maps()
    }
    fn coverage(&self, latitude: f64, longitude: f64, radius_m: f64) -> Vec<String> {
        self.inner.coverage(latitude, longitude, radius_m)
    }
    fn scene(&self, id: &str, max_points: usize) -> Option<sensloc::map::scene::MapScene> {
        self.inner.scene(id, max_points)
    }
    fn warm_up(&self) -> Result<(), LocalizeError> {
        self.inner.warm_up()
    }
    fn queue_depth(&self) -> Option<usize> {
        self.inner.queue_depth()
    }
    fn batch_size_counts(&self) -> Option<Vec<u64>> {
        self.inner.batch_size_counts()
    }
    fn map_failures(&self) -> Vec<MapLoadFailure> {
        self.inner.map_failures()
    }
    fn reload(&self) -> Option<anyhow::Result<Arc<dyn Engine>>> {
        let switch = self.switch.clone();
        self.inner.reload().map(|r| r.map(|inner| Arc::new(FaultyEngine { inner, switch }) as Arc<dyn Engine>))
    }
}
