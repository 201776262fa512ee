//! `--config RUN.toml`: every option of `mesopic run` and `mesopic record` as a flat TOML
//! table, keys named like the flags with `_` for `-` (`time_scale = 60`, `side_by_side = true`).
//! A flag on the command line overrides the file, the file overrides the built-in default.
//! An unknown key or a value of the wrong type is an error naming the file and the key (exit
//! 2); values are then checked by the same parsers as the flags, and their errors name the
//! file and the key too.
//!
//! Types: strings for specs (`source = "sim:moonlight"`, `size = "660x368"`), integers for
//! counts (`frames`, `seed`, `threads`, `queue`, `flush_every`), numbers for rates and times
//! (`fps`, `time_scale`, `duration`, `sink_delay_ms`), booleans for switches, and `bracket`
//! either `"auto"` / `"0.01,0.1"` or an array of seconds (`[0.01, 0.1]`).

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::CmdError;

/// The TOML type a key takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Str,
    Int,
    /// An integer or a float.
    Num,
    Bool,
    /// A string, or an array of numbers (joined with `,`).
    StrOrNums,
}

impl Kind {
    fn expected(self) -> &'static str {
        match self {
            Kind::Str => "a string",
            Kind::Int => "an integer",
            Kind::Num => "a number",
            Kind::Bool => "true or false",
            Kind::StrOrNums => "a string or an array of numbers",
        }
    }
}

/// A loaded config file: each key's value as the text its flag would take.
#[derive(Debug, Clone, Default)]
pub struct ConfigFile {
    path: String,
    values: BTreeMap<String, String>,
}

fn type_name(v: &toml::Value) -> &'static str {
    match v {
        toml::Value::String(_) => "a string",
        toml::Value::Integer(_) => "an integer",
        toml::Value::Float(_) => "a float",
        toml::Value::Boolean(_) => "a boolean",
        toml::Value::Datetime(_) => "a date",
        toml::Value::Array(_) => "an array",
        toml::Value::Table(_) => "a table",
    }
}

impl ConfigFile {
    /// Reads `path`; `keys` are the keys this command knows and their types.
    pub fn load(path: &Path, keys: &[(&str, Kind)]) -> Result<ConfigFile, CmdError> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| CmdError::Usage(format!("{name}: cannot read the config: {e}")))?;
        Self::parse(&text, &name, keys)
    }

    /// Parses config text; `name` is the file name for messages.
    pub fn parse(text: &str, name: &str, keys: &[(&str, Kind)]) -> Result<ConfigFile, CmdError> {
        let table: toml::Table = text.parse().map_err(|e: toml::de::Error| {
            // The message without toml's multi-line source excerpt, plus the line.
            let line = e
                .span()
                .map(|s| text[..s.start.min(text.len())].matches('\n').count() + 1);
            let at = line.map_or(String::new(), |l| format!(" (line {l})"));
            CmdError::Usage(format!(
                "{name}: not valid TOML{at}: {}",
                e.message().split_whitespace().collect::<Vec<_>>().join(" ")
            ))
        })?;
        let known: Vec<&str> = keys.iter().map(|k| k.0).collect();
        let mut values = BTreeMap::new();
        for (key, value) in &table {
            let Some(&(_, kind)) = keys.iter().find(|k| k.0 == key) else {
                return Err(CmdError::Usage(format!(
                    "{name}: unknown key `{key}`; known keys: {}",
                    known.join(", ")
                )));
            };
            let wrong = || {
                CmdError::Usage(format!(
                    "{name}: key `{key}`: expected {}, found {}",
                    kind.expected(),
                    type_name(value)
                ))
            };
            let text = match (kind, value) {
                (Kind::Str | Kind::StrOrNums, toml::Value::String(s)) => s.clone(),
                (Kind::Int, toml::Value::Integer(i)) => i.to_string(),
                (Kind::Num, toml::Value::Integer(i)) => i.to_string(),
                (Kind::Num, toml::Value::Float(f)) => f.to_string(),
                (Kind::Bool, toml::Value::Boolean(b)) => b.to_string(),
                (Kind::StrOrNums, toml::Value::Array(a)) => {
                    let mut parts = Vec::with_capacity(a.len());
                    for v in a {
                        match v {
                            toml::Value::Integer(i) => parts.push(i.to_string()),
                            toml::Value::Float(f) => parts.push(f.to_string()),
                            _ => return Err(wrong()),
                        }
                    }
                    parts.join(",")
                }
                _ => return Err(wrong()),
            };
            values.insert(key.clone(), text);
        }
        Ok(ConfigFile {
            path: name.to_string(),
            values,
        })
    }
}

/// One resolved option: its text and where it came from (for messages).
#[derive(Debug, Clone, PartialEq)]
pub struct Setting {
    pub value: String,
    /// (file, key) when the value came from a config file.
    from: Option<(String, String)>,
}

impl Setting {
    /// Runs a flag parser on the value; an error of a config value names the file and key.
    pub fn parse<T>(&self, f: impl FnOnce(&str) -> Result<T, CmdError>) -> Result<T, CmdError> {
        f(&self.value).map_err(|e| match (&self.from, e) {
            (Some((file, key)), CmdError::Usage(m)) => {
                CmdError::Usage(format!("{file}: key `{key}`: {m}"))
            }
            (_, e) => e,
        })
    }
}

/// Flags over the config over the defaults.
#[derive(Debug, Clone, Default)]
pub struct Resolver {
    config: Option<ConfigFile>,
}

impl Resolver {
    /// With the config file of `--config`, if any.
    pub fn new(config: Option<ConfigFile>) -> Resolver {
        Resolver { config }
    }

    /// The flag's value if given, else the config's, else `default` (`None`: unset).
    pub fn get(&self, flag: Option<&str>, key: &str, default: Option<&str>) -> Option<Setting> {
        if let Some(v) = flag {
            return Some(Setting {
                value: v.to_string(),
                from: None,
            });
        }
        if let Some(c) = &self.config {
            if let Some(v) = c.values.get(key) {
                return Some(Setting {
                    value: v.clone(),
                    from: Some((c.path.clone(), key.to_string())),
                });
            }
        }
        default.map(|d| Setting {
            value: d.to_string(),
            from: None,
        })
    }

    /// [`Resolver::get`] with a default, so always set.
    pub fn value(&self, flag: Option<&str>, key: &str, default: &str) -> Setting {
        self.get(flag, key, Some(default))
            .expect("a default is given")
    }

    /// A switch: the flag if set, else the config's boolean, else false.
    pub fn switch(&self, flag: bool, key: &str) -> bool {
        flag || self
            .config
            .as_ref()
            .and_then(|c| c.values.get(key))
            .is_some_and(|v| v == "true")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const KEYS: &[(&str, Kind)] = &[
        ("frames", Kind::Int),
        ("fps", Kind::Num),
        ("source", Kind::Str),
        ("side_by_side", Kind::Bool),
        ("bracket", Kind::StrOrNums),
    ];

    #[test]
    fn values_become_flag_text_and_flags_win() {
        let c = ConfigFile::parse(
            "frames = 12\nfps = 2.5\nsource = \"sim:chart\"\nside_by_side = true\n\
             bracket = [0.01, 1]\n",
            "run.toml",
            KEYS,
        )
        .unwrap();
        let r = Resolver::new(Some(c));
        assert_eq!(r.value(None, "frames", "90").value, "12");
        assert_eq!(r.value(Some("7"), "frames", "90").value, "7");
        assert_eq!(r.value(None, "fps", "10").value, "2.5");
        assert_eq!(r.value(None, "bracket", "auto").value, "0.01,1");
        assert_eq!(r.value(None, "seed", "1").value, "1");
        assert!(r.switch(false, "side_by_side"));
        // A parser's error on a config value names the file and the key.
        let e = r
            .value(None, "source", "")
            .parse(|_| -> Result<(), CmdError> { Err(CmdError::Usage("bad scheme".into())) })
            .unwrap_err();
        assert_eq!(e.to_string(), "run.toml: key `source`: bad scheme");
    }

    #[test]
    fn unknown_keys_wrong_types_and_bad_toml_name_file_and_key() {
        let e = ConfigFile::parse("frams = 3\n", "a.toml", KEYS).unwrap_err();
        assert_eq!(e.exit_code(), 2);
        assert!(
            e.to_string().starts_with("a.toml: unknown key `frams`"),
            "{e}"
        );
        let e = ConfigFile::parse("frames = \"ten\"\n", "a.toml", KEYS).unwrap_err();
        assert_eq!(
            e.to_string(),
            "a.toml: key `frames`: expected an integer, found a string"
        );
        let e = ConfigFile::parse("bracket = [\"x\"]\n", "a.toml", KEYS).unwrap_err();
        assert!(e.to_string().contains("key `bracket`"), "{e}");
        let e = ConfigFile::parse("\n\nframes = = 3\n", "a.toml", KEYS).unwrap_err();
        assert!(
            e.to_string().contains("a.toml: not valid TOML (line 3)"),
            "{e}"
        );
        assert!(!e.to_string().contains('\n'), "one line: {e}");
    }
}
