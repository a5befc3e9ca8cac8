//! How far DDS discovery reaches, as rmw reads it from the environment:
//! `ROS_AUTOMATIC_DISCOVERY_RANGE` (`LOCALHOST`, `SUBNET`, `OFF`, `SYSTEM_DEFAULT`; unset or
//! empty: `SUBNET`) and the older `ROS_LOCALHOST_ONLY=1` (`LOCALHOST`, when the range is not
//! set). The node applies it to RustDDS: `LOCALHOST` multicasts and advertises on loopback only,
//! `OFF` on no interface at all (the node is found by nobody, not even on this host).

use super::RosError;

/// See the module documentation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DiscoveryRange {
    Localhost,
    Subnet,
    Off,
}

impl DiscoveryRange {
    pub fn name(self) -> &'static str {
        match self {
            DiscoveryRange::Localhost => "LOCALHOST",
            DiscoveryRange::Subnet => "SUBNET",
            DiscoveryRange::Off => "OFF",
        }
    }
}

/// The range the environment asks for.
pub fn from_env() -> Result<DiscoveryRange, RosError> {
    let var = |k: &str| std::env::var(k).ok();
    if var("ROS_STATIC_PEERS").is_some_and(|v| !v.trim().is_empty()) {
        tracing::warn!(
            "ROS_STATIC_PEERS is set but not supported by this node (RustDDS): those peers are \
             found only if discovery reaches them"
        );
    }
    range_from(
        var("ROS_AUTOMATIC_DISCOVERY_RANGE").as_deref(),
        var("ROS_LOCALHOST_ONLY").as_deref(),
    )
}

fn range_from(
    range: Option<&str>,
    localhost_only: Option<&str>,
) -> Result<DiscoveryRange, RosError> {
    let localhost = match localhost_only.map(str::trim) {
        None | Some("") | Some("0") => false,
        Some("1") => true,
        Some(v) => {
            return Err(RosError::Domain(format!(
                "ROS_LOCALHOST_ONLY={v:?}: expected 0 or 1"
            )))
        }
    };
    let r = match range.map(str::trim) {
        None | Some("") => {
            return Ok(if localhost {
                DiscoveryRange::Localhost
            } else {
                DiscoveryRange::Subnet
            })
        }
        Some(v) => match v.to_ascii_uppercase().as_str() {
            "LOCALHOST" => DiscoveryRange::Localhost,
            "SUBNET" | "SYSTEM_DEFAULT" => DiscoveryRange::Subnet,
            "OFF" => DiscoveryRange::Off,
            _ => {
                return Err(RosError::Domain(format!(
                    "ROS_AUTOMATIC_DISCOVERY_RANGE={v:?}: expected LOCALHOST, SUBNET, OFF or \
                     SYSTEM_DEFAULT"
                )))
            }
        },
    };
    if localhost && r != DiscoveryRange::Localhost {
        tracing::warn!(
            "ROS_LOCALHOST_ONLY=1 and ROS_AUTOMATIC_DISCOVERY_RANGE={}: the range wins",
            r.name()
        );
    }
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_follows_rmw() {
        use DiscoveryRange::*;
        assert_eq!(range_from(None, None).unwrap(), Subnet);
        assert_eq!(range_from(None, Some("1")).unwrap(), Localhost);
        assert_eq!(range_from(Some(""), Some("1")).unwrap(), Localhost);
        assert_eq!(range_from(Some("localhost"), None).unwrap(), Localhost);
        assert_eq!(range_from(Some("OFF"), Some("0")).unwrap(), Off);
        assert_eq!(range_from(Some("SYSTEM_DEFAULT"), None).unwrap(), Subnet);
        assert_eq!(range_from(Some("SUBNET"), Some("1")).unwrap(), Subnet);
        let e = range_from(Some("LAN"), None).unwrap_err().to_string();
        assert!(
            e.contains("ROS_AUTOMATIC_DISCOVERY_RANGE") && e.contains("LAN"),
            "{e}"
        );
        assert!(range_from(None, Some("yes"))
            .unwrap_err()
            .to_string()
            .contains("ROS_LOCALHOST_ONLY"));
    }
}
