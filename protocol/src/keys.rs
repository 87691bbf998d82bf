//! Key-expression builders for every key of docs/CONTRACT.md §4, plus the wildcard subscriptions,
//! and the parsers of inbound keys and lease selectors.
//!
//! Keys are built only from validated ids, so no caller can produce a key that escapes its cell.
//!
//! The lease has two forms. The docs/CONTRACT.md §4 one,
//! `teleop/{cell}/site/lease?op=ID;action=ACTION`, names the operator in a selector parameter,
//! which Zenoh's access control cannot see. The keyed form,
//! `teleop/{cell}/site/lease/{op}?action=ACTION` (an addition to docs/CONTRACT.md §4), puts the
//! operator in the key, so a router ACL can grant each identity its own lease key only
//! (docs/SECURITY.md).

use crate::camera::CameraName;
use crate::ids::{CellId, OperatorId, check_id};

/// Top-level prefix of every Teleop key.
pub const ROOT: &str = "teleop";

/// The key expressions of one robot cell.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    cell: CellId,
    prefix: String,
}

impl Keys {
    /// Keys of cell `cell`.
    pub fn new(cell: &CellId) -> Self {
        Self {
            cell: cell.clone(),
            prefix: format!("{ROOT}/{}", cell.as_str()),
        }
    }

    /// The cell these keys belong to.
    pub fn cell(&self) -> &CellId {
        &self.cell
    }

    fn site(&self, leaf: &str) -> String {
        format!("{}/site/{leaf}", self.prefix)
    }

    /// `teleop/{cell}/operator/{op}/cmd`: `DeltaCommand`, operator → site.
    pub fn cmd(&self, op: &OperatorId) -> String {
        format!("{}/operator/{}/cmd", self.prefix, op.as_str())
    }
    /// `teleop/{cell}/operator/*/cmd`: the site's subscription to every operator's commands.
    pub fn cmd_all(&self) -> String {
        format!("{}/operator/*/cmd", self.prefix)
    }
    /// `teleop/{cell}/operator/{op}/clock`: the operator's clock queryable.
    pub fn clock(&self, op: &OperatorId) -> String {
        format!("{}/operator/{}/clock", self.prefix, op.as_str())
    }
    /// `teleop/{cell}/estop`: `EStop`, anyone → site.
    pub fn estop(&self) -> String {
        format!("{}/estop", self.prefix)
    }
    /// `teleop/{cell}/site/joint_states`.
    pub fn joint_states(&self) -> String {
        self.site("joint_states")
    }
    /// `teleop/{cell}/site/ee_pose`.
    pub fn ee_pose(&self) -> String {
        self.site("ee_pose")
    }
    /// `teleop/{cell}/site/wrench`.
    pub fn wrench(&self) -> String {
        self.site("wrench")
    }
    /// `teleop/{cell}/site/status`.
    pub fn status(&self) -> String {
        self.site("status")
    }
    /// `teleop/{cell}/site/events`.
    pub fn events(&self) -> String {
        self.site("events")
    }
    /// `teleop/{cell}/site/lease`: the lease queryable.
    pub fn lease(&self) -> String {
        self.site("lease")
    }
    /// Selector for a lease query: `teleop/{cell}/site/lease?op=ID;action=ACTION`.
    pub fn lease_selector(&self, op: &OperatorId, action: LeaseAction) -> String {
        format!(
            "{}?op={};action={}",
            self.lease(),
            op.as_str(),
            action.as_str()
        )
    }
    /// `teleop/{cell}/site/lease/{op}`: operator `op`'s own lease key (keyed form, an addition
    /// to docs/CONTRACT.md §4).
    pub fn lease_of(&self, op: &OperatorId) -> String {
        format!("{}/{}", self.lease(), op.as_str())
    }
    /// `teleop/{cell}/site/lease/*`: the site's queryable over every operator's lease key.
    pub fn lease_all(&self) -> String {
        format!("{}/*", self.lease())
    }
    /// Selector for a keyed lease query: `teleop/{cell}/site/lease/{op}?action=ACTION`.
    pub fn keyed_lease_selector(&self, op: &OperatorId, action: LeaseAction) -> String {
        format!("{}?action={}", self.lease_of(op), action.as_str())
    }
    /// The key a lease query of `op` goes to in `form`: [`Self::lease`] or [`Self::lease_of`].
    pub fn lease_key_in(&self, form: LeaseForm, op: &OperatorId) -> String {
        match form {
            LeaseForm::Legacy => self.lease(),
            LeaseForm::Keyed => self.lease_of(op),
        }
    }
    /// The selector of a lease query in `form`: [`Self::lease_selector`] or
    /// [`Self::keyed_lease_selector`].
    pub fn lease_selector_in(
        &self,
        form: LeaseForm,
        op: &OperatorId,
        action: LeaseAction,
    ) -> String {
        match form {
            LeaseForm::Legacy => self.lease_selector(op, action),
            LeaseForm::Keyed => self.keyed_lease_selector(op, action),
        }
    }
    /// Parses a keyed lease query: the operator from `key` (`teleop/{cell}/site/lease/{op}` of
    /// this cell), the action from `params` (`action=ACTION`). An `op=` parameter is allowed
    /// only if it names the key's operator.
    pub fn parse_keyed_lease(
        &self,
        key: &str,
        params: &str,
    ) -> Result<(OperatorId, LeaseAction), LeaseParamsError> {
        let not_lease = || LeaseParamsError::NotLeaseKey(key.to_owned());
        let id = key
            .strip_prefix(self.lease().as_str())
            .and_then(|r| r.strip_prefix('/'))
            .filter(|id| !id.contains('/'))
            .ok_or_else(not_lease)?;
        let op = OperatorId::new(id)?;
        let p = LeaseParams::parse(params);
        if let Some(other) = p.ops.iter().find(|o| **o != op.as_str()) {
            return Err(LeaseParamsError::OpMismatch {
                key: op.to_string(),
                param: (*other).to_owned(),
            });
        }
        Ok((op, p.action()?))
    }
    /// `teleop/{cell}/site/config`: the effective-configuration queryable.
    pub fn config(&self) -> String {
        self.site("config")
    }
    /// `teleop/{cell}/site/robot_description`: the URDF queryable.
    pub fn robot_description(&self) -> String {
        self.site("robot_description")
    }
    /// Liveliness token `teleop/{cell}/alive/site`.
    pub fn alive_site(&self) -> String {
        format!("{}/alive/site", self.prefix)
    }
    /// Liveliness token `teleop/{cell}/alive/operator/{op}`.
    pub fn alive_operator(&self, op: &OperatorId) -> String {
        format!("{}/alive/operator/{}", self.prefix, op.as_str())
    }
    /// `teleop/{cell}/alive/operator/*`: every operator's liveliness token.
    pub fn alive_operator_all(&self) -> String {
        format!("{}/alive/operator/*", self.prefix)
    }
    /// `teleop/{cell}/site/camera/{name}`: camera `name`'s H.264 access units.
    pub fn camera(&self, name: &CameraName) -> String {
        self.site(&format!("camera/{}", name.as_str()))
    }
    /// `teleop/{cell}/site/camera/*`: every camera's access units.
    pub fn camera_all(&self) -> String {
        self.site("camera/*")
    }
    /// `teleop/{cell}/site/camera/{name}/keyframe`: the queryable that forces an IDR.
    pub fn camera_keyframe(&self, name: &CameraName) -> String {
        format!("{}/keyframe", self.camera(name))
    }
    /// The camera name in a `…/site/camera/{name}` key of this cell; `None` for any other key.
    pub fn camera_of(&self, key: &str) -> Option<CameraName> {
        let name = key.strip_prefix(self.site("camera/").as_str())?;
        CameraName::new(name).ok()
    }
    /// `teleop/{cell}/operator/{op}/camera_drawn`: `CameraDrawn`, operator → site.
    pub fn camera_drawn(&self, op: &OperatorId) -> String {
        format!("{}/operator/{}/camera_drawn", self.prefix, op.as_str())
    }
    /// `teleop/{cell}/operator/*/camera_drawn`: the site's subscription to every draw report.
    pub fn camera_drawn_all(&self) -> String {
        format!("{}/operator/*/camera_drawn", self.prefix)
    }
    /// `teleop/{cell}/site/*`: everything the site publishes.
    pub fn site_all(&self) -> String {
        self.site("*")
    }
    /// `teleop/{cell}/**`: everything of this cell.
    pub fn all(&self) -> String {
        format!("{}/**", self.prefix)
    }

    /// The operator id in a `…/operator/{op}/cmd` (or `…/clock`, `…/camera_drawn`) key, or in an
    /// `…/alive/operator/{op}` token; `None` if the key is not of this cell or the id is invalid.
    pub fn operator_of(&self, key: &str) -> Option<OperatorId> {
        let rest = key.strip_prefix(&self.prefix)?.strip_prefix('/')?;
        let id = if let Some(r) = rest.strip_prefix("operator/") {
            let (id, leaf) = r.split_once('/')?;
            if leaf != "cmd" && leaf != "clock" && leaf != "camera_drawn" {
                return None;
            }
            id
        } else {
            rest.strip_prefix("alive/operator/")?
        };
        check_id(id).ok()?;
        OperatorId::new(id).ok()
    }
}

/// What a lease query asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LeaseAction {
    /// Take the lease if it is free (or already ours).
    Acquire,
    /// Extend a lease we hold.
    Renew,
    /// Give the lease back.
    Release,
}

impl LeaseAction {
    /// The selector spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Acquire => "acquire",
            Self::Renew => "renew",
            Self::Release => "release",
        }
    }
}

/// Which lease key an operator queries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LeaseForm {
    /// docs/CONTRACT.md §4: `teleop/{cell}/site/lease?op=ID;action=ACTION`.
    #[default]
    Legacy,
    /// `teleop/{cell}/site/lease/{op}?action=ACTION` (lets an ACL bind the lease to an identity).
    Keyed,
}

/// Why lease-query parameters are unusable.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum LeaseParamsError {
    /// `op=` is missing.
    #[error("lease query lacks op=ID")]
    MissingOp,
    /// `action=` is missing.
    #[error("lease query lacks action=acquire|renew|release")]
    MissingAction,
    /// The operator id is invalid.
    #[error("lease query op is invalid: {0}")]
    BadOp(#[from] crate::ids::IdError),
    /// The action is not one of the three.
    #[error("lease action {0:?} is not one of acquire, renew, release")]
    BadAction(String),
    /// A keyed lease query on a key that is not `teleop/{cell}/site/lease/{op}` of this cell.
    #[error("{0} is not a lease key teleop/{{cell}}/site/lease/{{op}} of this cell")]
    NotLeaseKey(String),
    /// A keyed lease query whose `op=` parameter names someone other than its key.
    #[error("lease query on the key of {key} names op={param:?}; the operator comes from the key")]
    OpMismatch {
        /// The operator of the key.
        key: String,
        /// The `op=` parameter given.
        param: String,
    },
}

/// The `op=` and `action=` parameters of a lease selector, as given.
struct LeaseParams<'a> {
    /// Every `op=` value, in order.
    ops: Vec<&'a str>,
    /// The last `action=` value.
    action: Option<&'a str>,
}

impl<'a> LeaseParams<'a> {
    /// Splits `;`-separated (or `&`-separated) `key=value` pairs; other keys are ignored.
    fn parse(params: &'a str) -> Self {
        let mut p = LeaseParams {
            ops: Vec::new(),
            action: None,
        };
        for pair in params.split([';', '&']).filter(|p| !p.is_empty()) {
            let (k, v) = pair.split_once('=').unwrap_or((pair, ""));
            match k {
                "op" => p.ops.push(v),
                "action" => p.action = Some(v),
                _ => {}
            }
        }
        p
    }

    fn action(&self) -> Result<LeaseAction, LeaseParamsError> {
        match self.action.ok_or(LeaseParamsError::MissingAction)? {
            "acquire" => Ok(LeaseAction::Acquire),
            "renew" => Ok(LeaseAction::Renew),
            "release" => Ok(LeaseAction::Release),
            other => Err(LeaseParamsError::BadAction(other.to_owned())),
        }
    }
}

/// Parses Zenoh selector parameters `op=ID;action=ACTION` (`;`-separated, `&` also accepted).
/// The last `op=` is the one that counts (as it always has in this form).
pub fn parse_lease_params(params: &str) -> Result<(OperatorId, LeaseAction), LeaseParamsError> {
    let p = LeaseParams::parse(params);
    let op = OperatorId::new(*p.ops.last().ok_or(LeaseParamsError::MissingOp)?)?;
    Ok((op, p.action()?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys() -> Keys {
        Keys::new(&CellId::new("cell1").unwrap())
    }

    #[test]
    fn every_key_of_design_section_4() {
        let k = keys();
        let op = OperatorId::new("alice").unwrap();
        assert_eq!(k.cmd(&op), "teleop/cell1/operator/alice/cmd");
        assert_eq!(k.cmd_all(), "teleop/cell1/operator/*/cmd");
        assert_eq!(k.estop(), "teleop/cell1/estop");
        assert_eq!(k.joint_states(), "teleop/cell1/site/joint_states");
        assert_eq!(k.ee_pose(), "teleop/cell1/site/ee_pose");
        assert_eq!(k.wrench(), "teleop/cell1/site/wrench");
        assert_eq!(k.status(), "teleop/cell1/site/status");
        assert_eq!(k.events(), "teleop/cell1/site/events");
        assert_eq!(k.lease(), "teleop/cell1/site/lease");
        assert_eq!(
            k.lease_selector(&op, LeaseAction::Renew),
            "teleop/cell1/site/lease?op=alice;action=renew"
        );
        assert_eq!(k.config(), "teleop/cell1/site/config");
        assert_eq!(k.robot_description(), "teleop/cell1/site/robot_description");
        assert_eq!(k.clock(&op), "teleop/cell1/operator/alice/clock");
        assert_eq!(k.alive_site(), "teleop/cell1/alive/site");
        assert_eq!(k.alive_operator(&op), "teleop/cell1/alive/operator/alice");
        assert_eq!(k.alive_operator_all(), "teleop/cell1/alive/operator/*");
        assert_eq!(k.all(), "teleop/cell1/**");
    }

    #[test]
    fn keyed_lease_keys() {
        let k = keys();
        let op = OperatorId::new("alice").unwrap();
        assert_eq!(k.lease_of(&op), "teleop/cell1/site/lease/alice");
        assert_eq!(k.lease_all(), "teleop/cell1/site/lease/*");
        assert_eq!(
            k.keyed_lease_selector(&op, LeaseAction::Release),
            "teleop/cell1/site/lease/alice?action=release"
        );
        assert_eq!(
            k.lease_selector_in(LeaseForm::Keyed, &op, LeaseAction::Acquire),
            "teleop/cell1/site/lease/alice?action=acquire"
        );
        assert_eq!(
            k.lease_selector_in(LeaseForm::Legacy, &op, LeaseAction::Acquire),
            k.lease_selector(&op, LeaseAction::Acquire)
        );
        assert_eq!(k.lease_key_in(LeaseForm::Legacy, &op), k.lease());
        assert_eq!(k.lease_key_in(LeaseForm::Keyed, &op), k.lease_of(&op));
        assert_eq!(LeaseForm::default(), LeaseForm::Legacy);
    }

    #[test]
    fn keyed_lease_parses_the_operator_from_the_key() {
        let k = keys();
        let key = "teleop/cell1/site/lease/alice";
        let (op, a) = k.parse_keyed_lease(key, "action=renew").unwrap();
        assert_eq!((op.as_str(), a), ("alice", LeaseAction::Renew));
        // Round trip of the builder.
        let sel = k.keyed_lease_selector(&op, LeaseAction::Release);
        let (key2, params) = sel.split_once('?').unwrap();
        assert_eq!(
            k.parse_keyed_lease(key2, params).unwrap(),
            (op.clone(), LeaseAction::Release)
        );
        // op= is tolerated when it agrees with the key, refused when it does not.
        assert_eq!(
            k.parse_keyed_lease(key, "op=alice;action=acquire")
                .unwrap()
                .1,
            LeaseAction::Acquire
        );
        let e = k
            .parse_keyed_lease(key, "op=bob;action=release")
            .unwrap_err();
        assert_eq!(
            e,
            LeaseParamsError::OpMismatch {
                key: "alice".into(),
                param: "bob".into()
            }
        );
        assert!(e.to_string().contains("alice") && e.to_string().contains("bob"));
        // Every op= must agree, not just the last one.
        assert!(matches!(
            k.parse_keyed_lease(key, "op=bob;op=alice;action=release"),
            Err(LeaseParamsError::OpMismatch { .. })
        ));
        assert_eq!(
            k.parse_keyed_lease(key, "op=alice"),
            Err(LeaseParamsError::MissingAction)
        );
        assert!(matches!(
            k.parse_keyed_lease(key, "action=steal"),
            Err(LeaseParamsError::BadAction(_))
        ));
    }

    #[test]
    fn keyed_lease_refuses_other_keys() {
        let k = keys();
        for key in [
            "teleop/cell1/site/lease",
            "teleop/cell1/site/lease/",
            "teleop/cell1/site/lease/alice/x",
            "teleop/cell2/site/lease/alice",
            "teleop/cell10/site/lease/alice",
            "teleop/cell1/site/leases/alice",
        ] {
            assert!(
                matches!(
                    k.parse_keyed_lease(key, "action=renew"),
                    Err(LeaseParamsError::NotLeaseKey(_) | LeaseParamsError::BadOp(_))
                ),
                "{key}"
            );
        }
        // A wildcard query reaches the site's `lease/*` queryable with its own key.
        for key in ["teleop/cell1/site/lease/*", "teleop/cell1/site/lease/$*"] {
            assert!(
                matches!(
                    k.parse_keyed_lease(key, "action=release"),
                    Err(LeaseParamsError::BadOp(_))
                ),
                "{key}"
            );
        }
    }

    #[test]
    fn operator_of_parses_only_this_cell() {
        let k = keys();
        assert_eq!(
            k.operator_of("teleop/cell1/operator/bob/cmd")
                .unwrap()
                .as_str(),
            "bob"
        );
        assert_eq!(
            k.operator_of("teleop/cell1/alive/operator/bob")
                .unwrap()
                .as_str(),
            "bob"
        );
        assert!(k.operator_of("teleop/cell2/operator/bob/cmd").is_none());
        assert!(k.operator_of("teleop/cell1/operator/bob/other").is_none());
        assert!(k.operator_of("teleop/cell1/operator/b@b/cmd").is_none());
        assert!(k.operator_of("teleop/cell10/operator/bob/cmd").is_none());
    }

    #[test]
    fn lease_params() {
        let (op, a) = parse_lease_params("op=alice;action=acquire").unwrap();
        assert_eq!((op.as_str(), a), ("alice", LeaseAction::Acquire));
        assert_eq!(
            parse_lease_params("action=release&op=x").unwrap().1,
            LeaseAction::Release
        );
        assert_eq!(
            parse_lease_params("action=renew"),
            Err(LeaseParamsError::MissingOp)
        );
        assert_eq!(
            parse_lease_params("op=a"),
            Err(LeaseParamsError::MissingAction)
        );
        assert!(matches!(
            parse_lease_params("op=a;action=steal"),
            Err(LeaseParamsError::BadAction(_))
        ));
        assert!(matches!(
            parse_lease_params("op=a/b;action=renew"),
            Err(LeaseParamsError::BadOp(_))
        ));
        // The last op= counts in the legacy form.
        assert_eq!(
            parse_lease_params("op=a;op=b;action=renew")
                .unwrap()
                .0
                .as_str(),
            "b"
        );
    }
}
