//! The operator lease (docs/CONTRACT.md §4): one operator at a time, TTL
//! renewed by accepted commands or an explicit renew; released on `release`, on the holder's
//! liveliness loss, or by an e-stop.
//!
//! Owns: the holder and its deadline ([`Lease::deadline_ns`], which the Zenoh side copies into
//! `ControlShared::set_lease_deadline` after every change so the control thread holds on expiry),
//! and reading a lease query of either form ([`parse_query`]).
//! Must never: read a clock (`now_ns` is the site monotonic clock, passed in), do I/O, or
//! decide a hold itself (the control thread does, from the deadline).

use teleop_protocol::keys::{LeaseAction, LeaseForm, parse_lease_params};
use teleop_protocol::{Keys, OperatorId};

/// Who asks for what in a lease query on `key` with `params` in `form`, or why the query is
/// refused before the lease is looked at. `legacy_selector`: whether the docs/CONTRACT.md §4
/// selector form (`…/site/lease?op=ID;action=…`) is honoured at this site.
pub fn parse_query(
    keys: &Keys,
    legacy_selector: bool,
    form: LeaseForm,
    key: &str,
    params: &str,
) -> Result<(OperatorId, LeaseAction), String> {
    match form {
        LeaseForm::Legacy if !legacy_selector => Err(format!(
            "the selector {}?op=ID;action=ACTION is disabled at this site \
             (lease.legacy_selector = false): query {}/ID?action=acquire|renew|release \
             instead (operator: [lease] keyed = true)",
            keys.lease(),
            keys.lease()
        )),
        LeaseForm::Legacy => parse_lease_params(params).map_err(|e| e.to_string()),
        LeaseForm::Keyed => keys
            .parse_keyed_lease(key, params)
            .map_err(|e| e.to_string()),
    }
}

/// Outcome of a lease request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LeaseOutcome {
    /// Granted (acquire or renew) until `expires_ns` (monotonic).
    Granted {
        /// Whether this request changed the holder (a fresh acquisition).
        changed: bool,
        /// Expiry, monotonic ns.
        expires_ns: u64,
    },
    /// Released by its holder.
    Released,
    /// Refused; the reason is for the requester.
    Refused(String),
}

/// Lease state.
#[derive(Debug, Clone)]
pub struct Lease {
    ttl_ns: u64,
    holder: Option<(OperatorId, u64)>,
    /// The holder whose lease expired last, until [`Lease::take_expired`] announces it.
    expired: Option<OperatorId>,
}

impl Lease {
    /// A free lease with time-to-live `ttl_ns`.
    pub fn new(ttl_ns: u64) -> Self {
        Self {
            ttl_ns,
            holder: None,
            expired: None,
        }
    }

    /// The current holder and expiry (monotonic ns), if the lease is held at `now_ns`.
    pub fn holder(&mut self, now_ns: u64) -> Option<(&OperatorId, u64)> {
        self.expire(now_ns);
        self.holder.as_ref().map(|(op, e)| (op, *e))
    }

    /// The holder and its deadline (monotonic ns) as they stand, even if the deadline has
    /// passed (no expiry here): what the control thread is told.
    pub fn deadline_ns(&self) -> Option<u64> {
        self.holder.as_ref().map(|(_, e)| *e)
    }

    /// Whether `op` holds the lease at `now_ns`.
    pub fn is_held_by(&mut self, op: &OperatorId, now_ns: u64) -> bool {
        self.holder(now_ns).is_some_and(|(h, _)| h == op)
    }

    /// Drops an expired holder; returns the operator whose lease just expired (also kept for
    /// [`Lease::take_expired`], whichever call noticed it).
    pub fn expire(&mut self, now_ns: u64) -> Option<OperatorId> {
        match &self.holder {
            Some((_, exp)) if *exp <= now_ns => {
                let op = self.holder.take().map(|(op, _)| op);
                self.expired.clone_from(&op);
                op
            }
            _ => None,
        }
    }

    /// The operator whose lease expired since the last call (at `now_ns` or before), once.
    pub fn take_expired(&mut self, now_ns: u64) -> Option<OperatorId> {
        self.expire(now_ns);
        self.expired.take()
    }

    /// Handles a lease query.
    pub fn request(&mut self, op: &OperatorId, action: LeaseAction, now_ns: u64) -> LeaseOutcome {
        self.expire(now_ns);
        let expires_ns = now_ns.saturating_add(self.ttl_ns);
        match (action, &self.holder) {
            (LeaseAction::Acquire, None) => {
                self.holder = Some((op.clone(), expires_ns));
                LeaseOutcome::Granted {
                    changed: true,
                    expires_ns,
                }
            }
            (LeaseAction::Acquire | LeaseAction::Renew, Some((h, _))) if h == op => {
                self.holder = Some((op.clone(), expires_ns));
                LeaseOutcome::Granted {
                    changed: false,
                    expires_ns,
                }
            }
            (LeaseAction::Acquire | LeaseAction::Renew, Some((h, _))) => {
                LeaseOutcome::Refused(format!("lease is held by {h}"))
            }
            (LeaseAction::Renew, None) => {
                LeaseOutcome::Refused("no lease to renew; acquire first".to_owned())
            }
            (LeaseAction::Release, Some((h, _))) if h == op => {
                self.holder = None;
                LeaseOutcome::Released
            }
            (LeaseAction::Release, _) => {
                LeaseOutcome::Refused(format!("{op} does not hold the lease"))
            }
        }
    }

    /// Renews the holder's lease because one of its commands was accepted.
    pub fn touch(&mut self, op: &OperatorId, now_ns: u64) {
        if let Some((h, exp)) = &mut self.holder {
            if h == op && *exp > now_ns {
                *exp = now_ns.saturating_add(self.ttl_ns);
            }
        }
    }

    /// Revokes the lease (e-stop, liveliness loss of the holder); returns the former holder.
    pub fn revoke(&mut self) -> Option<OperatorId> {
        self.holder.take().map(|(op, _)| op)
    }

    /// Revokes only if `op` holds it.
    pub fn revoke_if(&mut self, op: &OperatorId) -> bool {
        if self.holder.as_ref().is_some_and(|(h, _)| h == op) {
            self.holder = None;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn op(s: &str) -> OperatorId {
        OperatorId::new(s).unwrap()
    }

    #[test]
    fn one_holder_at_a_time() {
        let mut l = Lease::new(1000 * MS);
        assert!(matches!(
            l.request(&op("a"), LeaseAction::Acquire, 0),
            LeaseOutcome::Granted { changed: true, .. }
        ));
        assert!(matches!(
            l.request(&op("b"), LeaseAction::Acquire, 10 * MS),
            LeaseOutcome::Refused(r) if r.contains("held by a")
        ));
        assert!(matches!(
            l.request(&op("b"), LeaseAction::Release, 10 * MS),
            LeaseOutcome::Refused(_)
        ));
        assert!(l.is_held_by(&op("a"), 10 * MS));
    }

    #[test]
    fn ttl_expires_and_renews() {
        let mut l = Lease::new(1000 * MS);
        l.request(&op("a"), LeaseAction::Acquire, 0);
        assert!(l.is_held_by(&op("a"), 999 * MS));
        assert!(
            !l.is_held_by(&op("a"), 1000 * MS),
            "expires at exactly the TTL"
        );
        l.request(&op("a"), LeaseAction::Acquire, 2000 * MS);
        l.touch(&op("a"), 2900 * MS);
        assert!(l.is_held_by(&op("a"), 3800 * MS), "a command renews");
        assert!(matches!(
            l.request(&op("a"), LeaseAction::Renew, 3850 * MS),
            LeaseOutcome::Granted { changed: false, expires_ns } if expires_ns == 4850 * MS
        ));
        assert!(matches!(
            l.request(&op("b"), LeaseAction::Acquire, 4850 * MS),
            LeaseOutcome::Granted { changed: true, .. }
        ));
    }

    #[test]
    fn release_and_revoke() {
        let mut l = Lease::new(1000 * MS);
        l.request(&op("a"), LeaseAction::Acquire, 0);
        assert_eq!(
            l.request(&op("a"), LeaseAction::Release, 1),
            LeaseOutcome::Released
        );
        assert!(l.holder(2).is_none());
        l.request(&op("a"), LeaseAction::Acquire, 3);
        assert!(!l.revoke_if(&op("b")));
        assert_eq!(l.revoke(), Some(op("a")));
        assert!(matches!(
            l.request(&op("a"), LeaseAction::Renew, 4),
            LeaseOutcome::Refused(_)
        ));
    }

    #[test]
    fn deadline_follows_grant_renew_touch_release_and_revoke() {
        let mut l = Lease::new(1000 * MS);
        assert_eq!(l.deadline_ns(), None);
        l.request(&op("a"), LeaseAction::Acquire, 0);
        assert_eq!(l.deadline_ns(), Some(1000 * MS));
        l.request(&op("a"), LeaseAction::Renew, 300 * MS);
        assert_eq!(l.deadline_ns(), Some(1300 * MS));
        l.touch(&op("a"), 500 * MS);
        assert_eq!(l.deadline_ns(), Some(1500 * MS));
        // A passed deadline is reported as it is (the control thread holds on it) until expired.
        assert_eq!(l.deadline_ns(), Some(1500 * MS));
        assert_eq!(l.expire(1500 * MS), Some(op("a")));
        assert_eq!(l.deadline_ns(), None);
        l.request(&op("a"), LeaseAction::Acquire, 2000 * MS);
        l.request(&op("a"), LeaseAction::Release, 2100 * MS);
        assert_eq!(l.deadline_ns(), None);
        l.request(&op("a"), LeaseAction::Acquire, 2200 * MS);
        l.revoke();
        assert_eq!(l.deadline_ns(), None);
    }

    #[test]
    fn legacy_form_refused_when_disabled() {
        let keys = Keys::new(&teleop_protocol::CellId::new("cell1").unwrap());
        let q =
            |legacy, form, key: &str, params: &str| parse_query(&keys, legacy, form, key, params);
        let lease = keys.lease();
        assert_eq!(
            q(true, LeaseForm::Legacy, &lease, "op=alice;action=acquire"),
            Ok((op("alice"), LeaseAction::Acquire))
        );
        assert!(matches!(
            q(false, LeaseForm::Legacy, &lease, "op=alice;action=acquire"),
            Err(r) if r.contains("legacy_selector = false")
        ));
        assert_eq!(
            q(
                false,
                LeaseForm::Keyed,
                &format!("{lease}/bob"),
                "action=renew"
            ),
            Ok((op("bob"), LeaseAction::Renew))
        );
        assert!(q(true, LeaseForm::Legacy, &lease, "op=a/b;action=acquire").is_err());
    }

    #[test]
    fn touch_does_not_resurrect_an_expired_lease() {
        let mut l = Lease::new(100);
        l.request(&op("a"), LeaseAction::Acquire, 0);
        l.touch(&op("a"), 150);
        assert!(l.holder(150).is_none());
    }
}
