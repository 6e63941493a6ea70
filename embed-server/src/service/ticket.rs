//! A request's claim on its work, shared by its jobs and items.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use super::ServiceError;

/// Whether a request still wants its work: not cancelled (failed, or its
/// client gone) and not past its deadline. Shared by its jobs and items.
#[derive(Debug, Clone)]
pub struct Ticket {
    deadline: Instant,
    cancelled: Arc<AtomicBool>,
}

/// Cancels its request's [`Ticket`] when the request's future ends, however
/// it ends.
pub(super) struct CancelOnDrop(Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::SeqCst);
    }
}

impl Ticket {
    pub(super) fn new(deadline: Instant) -> (Self, CancelOnDrop) {
        let cancelled = Arc::new(AtomicBool::new(false));
        (
            Self {
                deadline,
                cancelled: cancelled.clone(),
            },
            CancelOnDrop(cancelled),
        )
    }

    pub fn is_live(&self) -> bool {
        !self.cancelled.load(Ordering::SeqCst) && Instant::now() < self.deadline
    }

    pub(super) fn check(&self) -> Result<(), ServiceError> {
        if self.is_live() {
            Ok(())
        } else {
            Err(ServiceError::Timeout)
        }
    }
}
