//! What a table product is of (DESIGN.md §11 "Products", issue #16 item 1): the key-value
//! metadata every Parquet product carries, so that a table found alone — or read with others
//! through a glob — says which exposure, night, target and configuration it belongs to without
//! the name of its directory.
//!
//! The exposure's part is [`crate::io::ExposureIdentity`] (the batch names OUTDIRs with the
//! same function); to it come the product's name, the gravity-ft version and the hash of the
//! effective core configuration. docs/formats.md "Identity of a table" lists the keys.

use crate::config::CoreConfig;
use crate::io::identity::IDENTITY_KEYS;
use crate::io::{ExposureIdentity, ExposureSource, Recording};

/// The key of the version.
pub const VERSION_KEY: &str = "gravity_ft_version";
/// The key of the configuration hash.
pub const CONFIG_HASH_KEY: &str = "core_config_hash";
/// The key of the product's name (`telemetry`, `pol`, `psd`, `residuals`, `baselines`, `ar`,
/// `manifest`).
pub const PRODUCT_KEY: &str = "product";

/// The identity of the tables of one exposure: its [`ExposureIdentity`] as key-value pairs and
/// the configuration's hash.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TableIdentity {
    /// [`ExposureIdentity::key_values`], or the same keys taken from an input table.
    pub exposure: Vec<(String, String)>,
    /// [`config_hash`] of the core configuration the products were made with; empty when no
    /// core ran (fit-atmosphere on a plain table).
    pub core_config_hash: String,
}

/// `blake3:` and 16 hex digits of the effective core configuration (as `summary.json`'s
/// `config` holds it): equal for two products made with the same settings, whether they came
/// from the defaults, `--config`, `--ar` or a truth file. Not the batch manifest's
/// `config_hash`, which hashes the batch's options and `--config` file to decide whether a
/// unit is done.
pub fn config_hash(config: &CoreConfig) -> String {
    // serde_json of a struct is deterministic (fields in declaration order).
    let text = serde_json::to_string(config).unwrap_or_default();
    format!("blake3:{}", &blake3::hash(text.as_bytes()).to_hex()[..16])
}

impl TableIdentity {
    /// The identity of the exposure `rec` read from `source`, made with `config`.
    pub fn of_recording(
        rec: &dyn Recording,
        source: &ExposureSource,
        config: &CoreConfig,
    ) -> TableIdentity {
        TableIdentity {
            exposure: ExposureIdentity::from_header(
                rec.header(),
                source,
                rec.acquisition_start_ns(),
            )
            .key_values(),
            core_config_hash: config_hash(config),
        }
    }

    /// The identity carried by the key-value metadata of an input table (replay's `pol.parquet`
    /// given to fit-atmosphere), so that a product made from a product still says what it is
    /// of; keys the input lacks are empty (numbers `NaN`), as for an unknown exposure.
    pub fn of_metadata(metadata: &[(String, String)]) -> TableIdentity {
        let get = |k: &str| metadata.iter().find(|(key, _)| key == k).map(|(_, v)| v);
        TableIdentity {
            exposure: IDENTITY_KEYS
                .iter()
                .map(|&k| {
                    let unknown = if is_numeric_key(k) { "NaN" } else { "" };
                    (
                        k.to_string(),
                        get(k).cloned().unwrap_or_else(|| unknown.into()),
                    )
                })
                .collect(),
            core_config_hash: get(CONFIG_HASH_KEY).cloned().unwrap_or_default(),
        }
    }

    /// The exposure's night (`night` column of the residual and baseline tables).
    pub fn night(&self) -> &str {
        self.value("night")
    }

    /// The exposure's identity (`exposure_id` column).
    pub fn exposure_id(&self) -> &str {
        self.value("exposure_id")
    }

    fn value(&self, key: &str) -> &str {
        self.exposure
            .iter()
            .find(|(k, _)| k == key)
            .map_or("", |(_, v)| v.as_str())
    }

    /// The key-value metadata of the table `product`: the product's name, the exposure's
    /// identity, the configuration's hash and the version, always the same keys in the same
    /// order.
    pub fn metadata(&self, product: &str) -> Vec<(String, String)> {
        let mut kv = vec![(PRODUCT_KEY.to_string(), product.to_string())];
        kv.extend(self.exposure.iter().cloned());
        kv.push((CONFIG_HASH_KEY.into(), self.core_config_hash.clone()));
        kv.push((VERSION_KEY.into(), env!("CARGO_PKG_VERSION").into()));
        kv
    }
}

/// The identity keys whose values are numbers (`NaN` when unknown).
fn is_numeric_key(k: &str) -> bool {
    matches!(k, "ra_deg" | "dec_deg" | "mjd_obs" | "rate_hz")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metadata_keys_are_fixed_and_inherited() {
        let known = TableIdentity {
            exposure: vec![
                ("night".into(), "2026-12-10".into()),
                ("exposure_id".into(), "GRAVI.x".into()),
                ("mjd_obs".into(), "61384.5".into()),
            ],
            core_config_hash: "blake3:0123".into(),
        };
        let kv = known.metadata("pol");
        // What fit-atmosphere makes of replay's pol.parquet: the same exposure, the keys it
        // lacked filled as unknown, in the fixed order.
        let inherited = TableIdentity::of_metadata(&kv);
        assert_eq!(inherited.night(), "2026-12-10");
        assert_eq!(inherited.exposure_id(), "GRAVI.x");
        assert_eq!(inherited.core_config_hash, "blake3:0123");
        let keys: Vec<String> = inherited.exposure.iter().map(|(k, _)| k.clone()).collect();
        assert_eq!(keys, IDENTITY_KEYS);
        let value = |k: &str| {
            inherited
                .exposure
                .iter()
                .find(|(x, _)| x == k)
                .unwrap()
                .1
                .clone()
        };
        assert_eq!(value("mjd_obs"), "61384.5");
        assert_eq!(value("ra_deg"), "NaN");
        assert_eq!(value("target"), "");
        let out = inherited.metadata("ar");
        assert_eq!(out[0], ("product".into(), "ar".into()));
        assert_eq!(out.len(), IDENTITY_KEYS.len() + 3);
        assert_eq!(out.last().unwrap().0, VERSION_KEY);
    }

    #[test]
    fn the_configuration_hash_follows_the_configuration() {
        let a = CoreConfig::default();
        let mut b = a.clone();
        assert_eq!(config_hash(&a), config_hash(&b));
        b.rate_hz *= 2.0;
        assert_ne!(config_hash(&a), config_hash(&b));
        assert!(config_hash(&a).starts_with("blake3:") && config_hash(&a).len() == 23);
    }
}
