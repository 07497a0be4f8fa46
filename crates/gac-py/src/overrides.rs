//! Config fields set by name: the Python API's `gac.GAC(env, batch_size=32, warmup_steps=500)`
//! and `gac.run(config={...})`, onto [`Config`].
//!
//! A bare name is looked up in the algorithm's own section first (`gac` or `td3`, so that
//! `batch_size` means the trained algorithm's), then in `train`; `section.field` reaches any
//! section. Values go through serde, as a TOML file's would, with JSON as the intermediate
//! form because it has a `null` for the `Option` fields (`actor_grad_clip=None`: no clipping),
//! which TOML lacks. A target distribution may be given by its kind alone (`target="uniform"`).
//! Unknown names and values of the wrong type are errors naming the field and the valid names;
//! the result is validated like a loaded config.

use gac_core::config::{Algorithm, Config};
use serde_json::{Map, Value};

/// A field name and its new value.
pub type Override = (String, Value);

const SECTIONS: [&str; 4] = ["train", "gac", "td3", "sac"];

fn section_of(algorithm: Algorithm) -> &'static str {
    match algorithm {
        Algorithm::Gac => "gac",
        Algorithm::Td3 => "td3",
        Algorithm::Sac => "sac",
    }
}

fn as_json(config: &Config) -> Result<Map<String, Value>, String> {
    match serde_json::to_value(config) {
        Ok(Value::Object(map)) => Ok(map),
        Ok(other) => Err(format!("a config serialised to {other}, not an object")),
        Err(e) => Err(format!("serialising the config: {e}")),
    }
}

fn fields<'a>(root: &'a Map<String, Value>, section: &str) -> Vec<&'a str> {
    root.get(section).and_then(Value::as_object).map(|m| m.keys().map(String::as_str).collect()).unwrap_or_default()
}

/// `NAME=VALUE` from the command line (`--set gac.actor_lr=1e-4`): the value as JSON where it
/// parses, else as a string, so that `target=uniform` needs no quotes.
pub fn parse_assignment(text: &str) -> Result<Override, String> {
    let Some((name, value)) = text.split_once('=') else {
        return Err(format!("`{text}`: expected NAME=VALUE, as in gac.actor_lr=1e-4"));
    };
    let name = name.trim();
    if name.is_empty() {
        return Err(format!("`{text}`: the field's name is missing before `=`"));
    }
    let value = value.trim();
    Ok((name.to_string(), serde_json::from_str(value).unwrap_or_else(|_| Value::String(value.to_string()))))
}

/// The names a bare override may use for `config`'s algorithm: its own section's fields, then
/// `train`'s (`section.field` reaches every section).
pub fn valid_names(config: &Config) -> Vec<String> {
    let Ok(root) = as_json(config) else { return Vec::new() };
    let own = section_of(config.algorithm);
    let mut names: Vec<String> = fields(&root, own).into_iter().map(str::to_string).collect();
    for f in fields(&root, "train") {
        if !names.iter().any(|n| n == f) {
            names.push(f.to_string());
        }
    }
    names
}

/// `(section, field)` for `name`, or an error listing the valid names.
fn resolve(root: &Map<String, Value>, config: &Config, name: &str) -> Result<(String, String), String> {
    if let Some((section, field)) = name.split_once('.') {
        if SECTIONS.contains(&section) && fields(root, section).contains(&field) {
            return Ok((section.into(), field.into()));
        }
    } else {
        for section in [section_of(config.algorithm), "train"] {
            if fields(root, section).contains(&name) {
                return Ok((section.into(), name.into()));
            }
        }
    }
    Err(format!(
        "unknown config field `{name}` for {}; valid names: {} (or `section.field` with section train, gac, td3 or sac)",
        section_of(config.algorithm).to_uppercase(),
        valid_names(config).join(", ")
    ))
}

/// Sets every override on `config`, in order, and validates the result; on error `config` is
/// left as it was.
pub fn apply(config: &mut Config, overrides: &[Override]) -> Result<(), String> {
    if overrides.is_empty() {
        return Ok(());
    }
    let mut root = as_json(config)?;
    let mut result = config.clone();
    for (name, value) in overrides {
        let (section, field) = resolve(&root, config, name)?;
        let Some(Value::Object(table)) = root.get_mut(&section) else {
            return Err(format!("the config has no `{section}` section"));
        };
        let mut value = value.clone();
        // `target="uniform"`: a kind-tagged table given by its kind.
        if let (Some(Value::Object(old)), Value::String(kind)) = (table.get(&field), &value) {
            if old.contains_key("kind") {
                value = Value::Object(Map::from_iter([("kind".to_string(), Value::String(kind.clone()))]));
            }
        }
        table.insert(field.clone(), value.clone());
        // One field at a time, so that a type error names the field (serde's does not).
        result = serde_json::from_value(Value::Object(root.clone()))
            .map_err(|e| format!("config field `{section}.{field}` = {value}: {e}"))?;
    }
    result.validate().map_err(|e| e.to_string())?;
    *config = result;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn set(config: &mut Config, pairs: &[(&str, Value)]) -> Result<(), String> {
        let o: Vec<Override> = pairs.iter().map(|(n, v)| (n.to_string(), v.clone())).collect();
        apply(config, &o)
    }

    #[test]
    fn bare_names_prefer_the_algorithms_section_then_train() {
        let mut c = Config::fast();
        set(&mut c, &[("batch_size", json!(32)), ("warmup_steps", json!(500)), ("actor_lr", json!(1))]).unwrap();
        assert_eq!((c.gac.batch_size, c.td3.batch_size, c.train.warmup_steps), (32, 256, 500));
        assert_eq!(c.gac.actor_lr, 1.0);
        c.algorithm = Algorithm::Td3;
        set(&mut c, &[("batch_size", json!(100)), ("gac.samples", json!(4))]).unwrap();
        assert_eq!((c.gac.batch_size, c.td3.batch_size, c.gac.samples), (32, 100, 4));
    }

    #[test]
    fn options_enums_and_tagged_tables() {
        let mut c = Config::fast();
        set(&mut c, &[("actor_grad_clip", Value::Null), ("actor", json!("iqn")), ("target", json!("uniform"))])
            .unwrap();
        assert_eq!(c.gac.actor_grad_clip, None);
        assert_eq!(c.gac.actor, gac_core::config::ActorKind::Iqn);
        assert_eq!(c.gac.target, gac_core::config::TargetDistribution::Uniform);
        set(&mut c, &[("target", json!({"kind": "boltzmann", "temperature": 0.5}))]).unwrap();
        assert_eq!(c.gac.target, gac_core::config::TargetDistribution::Boltzmann { temperature: 0.5 });
    }

    /// The preset switches reach the config from Python's keyword arguments (and from there the
    /// agent: `crates/gac-core/tests/switches.rs`).
    #[test]
    fn the_preset_switches_are_overridable() {
        use gac_core::actor::PrevActionEmbedding;
        use gac_core::config::{EvalPolicy, WeightNormalization};
        let mut c = Config::fast();
        set(
            &mut c,
            &[
                ("prev_action_embedding", json!("reference")),
                ("weight_normalization", json!("none")),
                ("value_top_fraction", json!(0.7)),
                ("critic_clip_joint", json!(true)),
                ("eval_policy", json!("best_of_n")),
                ("eval_samples", json!(4)),
                ("learning_starts", json!(2048)),
                ("update_every", json!(2048)),
            ],
        )
        .unwrap();
        assert_eq!(c.gac.prev_action_embedding, PrevActionEmbedding::Reference);
        assert_eq!(c.gac.weight_normalization, WeightNormalization::None);
        assert_eq!((c.gac.value_top_fraction, c.gac.critic_clip_joint), (Some(0.7), true));
        assert_eq!((c.gac.eval_policy, c.gac.eval_samples), (EvalPolicy::BestOfN, 4));
        assert_eq!((c.train.learning_starts, c.train.update_every), (Some(2048), 2048));
        set(&mut c, &[("learning_starts", Value::Null), ("value_top_fraction", Value::Null)]).unwrap();
        assert_eq!((c.train.learning_starts, c.gac.value_top_fraction), (None, None));
    }

    #[test]
    fn errors_name_the_field_and_leave_the_config() {
        let mut c = Config::fast();
        let before = c.clone();
        let e = set(&mut c, &[("batch_size", json!(32)), ("no_such_field", json!(1))]).unwrap_err();
        assert!(e.contains("no_such_field") && e.contains("valid names") && e.contains("warmup_steps"), "{e}");
        assert!(!e.contains("policy_delay"), "TD3-only names are not offered for GAC: {e}");
        let e = set(&mut c, &[("batch_size", json!(1.5))]).unwrap_err();
        assert!(e.contains("gac.batch_size") && e.contains("1.5"), "{e}");
        let e = set(&mut c, &[("gamma", json!(2.0))]).unwrap_err();
        assert!(e.contains("gac.gamma"), "{e}");
        let e = set(&mut c, &[("td3.nope", json!(2.0))]).unwrap_err();
        assert!(e.contains("td3.nope"), "{e}");
        assert_eq!(c, before);
    }

    #[test]
    fn command_line_assignments_parse_as_json_or_as_strings() {
        assert_eq!(parse_assignment("gac.actor_lr=1e-4"), Ok(("gac.actor_lr".into(), json!(1e-4))));
        assert_eq!(parse_assignment(" batch_size = 128 "), Ok(("batch_size".into(), json!(128))));
        assert_eq!(parse_assignment("actor_grad_clip=null"), Ok(("actor_grad_clip".into(), Value::Null)));
        assert_eq!(parse_assignment("target=uniform"), Ok(("target".into(), json!("uniform"))));
        assert_eq!(parse_assignment("env_kwargs={\"a\": 1}"), Ok(("env_kwargs".into(), json!({"a": 1}))));
        assert!(parse_assignment("actor_lr").unwrap_err().contains("NAME=VALUE"));
        assert!(parse_assignment("=3").unwrap_err().contains("name is missing"));
        // Parsed pairs reach the config as the Python front end's do.
        let mut c = Config::default();
        let o: Vec<Override> =
            ["actor_lr=1e-5", "target=uniform"].iter().map(|a| parse_assignment(a).unwrap()).collect();
        apply(&mut c, &o).unwrap();
        assert_eq!(c.gac.actor_lr, 1e-5);
        assert_eq!(serde_json::to_value(c.gac.target).unwrap()["kind"], json!("uniform"));
    }
}
