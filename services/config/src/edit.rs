//! Editing config.yaml in place, as a person would: the value at a key's whole path
//! (`stage.turntable.backlash`) is replaced, and every other line (comments, blank lines, the
//! key's own comment and indentation) stays as it was. The result must still be a valid
//! config before it replaces the file. Written by hand because a YAML round trip through
//! serde would drop every comment, and the comments are the config's documentation.

use std::path::Path;

use super::{Config, ConfigError};

#[derive(Debug, thiserror::Error)]
pub enum EditError {
    #[error("{file}: cannot read: {err}")]
    Read { file: String, err: std::io::Error },
    #[error("{file}: no key {path} to replace (a key is its whole path, as nested in the file)")]
    Missing { file: String, path: String },
    #[error("setting {keys} would leave the file invalid: {err}")]
    Invalid { keys: String, err: ConfigError },
    #[error("writing {file}: {err}")]
    Write { file: String, err: std::io::Error },
}

/// `text` with the values of `keys` replaced. A key is its whole path, dotted
/// (`stage.rail.backlash`, `estimator.repeat_noise.bias_px_per_m`): block mappings are
/// followed by indentation, and a last step may be inside an inline mapping
/// (`repeat_noise: { enabled: true, bias_px_per_m: 0.135 }`). `Err` names the first key not
/// found.
pub fn with_values(text: &str, keys: &[(&str, String)]) -> Result<String, String> {
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    for (key, value) in keys {
        let path: Vec<&str> = key.split('.').collect();
        let (i, range) = locate(&lines, &path).ok_or_else(|| key.to_string())?;
        if range.is_empty() {
            // A block mapping's key: the new value replaces the block, its lines too.
            let indent = lines[i].len() - lines[i].trim_start().len();
            let block = block_len(&lines[i + 1..], indent);
            lines.drain(i + 1..i + 1 + block);
            // The value follows the key's colon (the blanks after it led to a comment).
            let colon = lines[i][..range.start].rfind(':').map_or(range.start, |c| c + 1);
            lines[i] = spliced(&lines[i], colon..range.start, &format!(" {value}"));
        } else {
            lines[i] = spliced(&lines[i], range, value);
        }
    }
    let mut out = lines.join("\n");
    if text.ends_with('\n') {
        out.push('\n');
    }
    Ok(out)
}

/// How many of `lines` belong to a block under a key indented `indent`: up to the first line
/// indented no deeper (blank lines and comments before it stay outside the block), a block
/// sequence's items included where they stand at the key's own indentation (`key:` then
/// `- 1.0` below it, as many YAML writers put them).
fn block_len(lines: &[String], indent: usize) -> usize {
    let mut len = 0;
    for (k, line) in lines.iter().enumerate() {
        let trimmed = line.trim_start();
        if trimmed.is_empty() || trimmed.starts_with('#') {
            continue;
        }
        let at = line.len() - trimmed.len();
        let item = trimmed == "-" || trimmed.starts_with("- ");
        if at < indent || (at == indent && !item) {
            break;
        }
        len = k + 1;
    }
    len
}

/// The line holding the value at `path` (top-level section first) and the value's byte range
/// in it.
fn locate(lines: &[String], path: &[&str]) -> Option<(usize, std::ops::Range<usize>)> {
    // The block mapping keys enclosing the current line, with their indentation.
    let mut enclosing: Vec<(usize, &str)> = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        let code = line.split(" #").next().unwrap_or("");
        let trimmed = code.trim_start();
        let indent = code.len() - trimmed.len();
        let Some((key, _)) = trimmed.split_once(':') else { continue };
        if key.is_empty() || trimmed.starts_with('#') || trimmed.starts_with('-') {
            continue;
        }
        while enclosing.last().is_some_and(|&(at, _)| at >= indent) {
            enclosing.pop();
        }
        enclosing.push((indent, key));
        let depth = enclosing.len();
        if depth > path.len() || enclosing.iter().zip(path).any(|(&(_, k), p)| k != *p) {
            continue;
        }
        let value_start = indent + key.len() + 1;
        let value =
            value_start + (code.len() - value_start - code[value_start..].trim_start().len());
        let value_end = code.trim_end().len().max(value);
        if depth == path.len() {
            return Some((i, value..value_end));
        }
        if depth + 1 == path.len() && code[value..].starts_with('{') {
            return inline_value(&code[value..value_end], path[depth])
                .map(|r| (i, r.start + value..r.end + value));
        }
    }
    None
}

/// The byte range of `key`'s value in the inline mapping `flow` (`{ a: 1, b: [2, 3] }`), at
/// its top level: from after its `key:` to the next `,` or `}` outside brackets and quotes.
fn inline_value(flow: &str, key: &str) -> Option<std::ops::Range<usize>> {
    let (mut depth, mut quoted, mut item, mut start) = (0, false, 1, None);
    for (at, c) in flow.char_indices() {
        match c {
            '"' => quoted = !quoted,
            _ if quoted => {}
            ',' | '}' if depth == 1 && start.is_some() => {
                let s: usize = start?;
                return Some(s..s + flow[s..at].trim_end().len());
            }
            '{' | '[' => depth += 1,
            '}' | ']' => depth -= 1,
            ',' if depth == 1 => item = at + 1,
            ':' if depth == 1 && start.is_none() && flow[item..at].trim() == key => {
                let rest = &flow[at + 1..];
                start = Some(at + 1 + (rest.len() - rest.trim_start().len()));
            }
            _ => {}
        }
    }
    None
}

/// `line` with the bytes `range` replaced by `value`; a comment after it keeps its column
/// where the new value leaves room.
fn spliced(line: &str, range: std::ops::Range<usize>, value: &str) -> String {
    let comment = line.find(" #").map(|i| i + 1).filter(|&hash| hash >= range.end);
    let code_end = comment.map_or(line.len(), |hash| hash);
    let new = format!("{}{value}{}", &line[..range.start], line[range.end..code_end].trim_end());
    match comment {
        Some(hash) => {
            format!("{new}{}{}", " ".repeat(hash.saturating_sub(new.len()).max(2)), &line[hash..])
        }
        None => new,
    }
}

/// Replace the values of `keys` (whole paths) in the config file at `path`: all of them or,
/// if one is missing or the result would be invalid, none.
pub fn set_in_place(path: &Path, keys: &[(&str, String)]) -> Result<(), EditError> {
    let file = path.display().to_string();
    let text =
        std::fs::read_to_string(path).map_err(|err| EditError::Read { file: file.clone(), err })?;
    let out = check_edit(&text, path, keys)?;
    std::fs::write(path, out).map_err(|err| EditError::Write { file, err })
}

/// `text` (of the file `path`) with `keys` set, checked to be a valid config: what
/// `set_in_place` would write. A tool that will write values it has yet to compute checks
/// the edit first with the values there are now.
pub fn check_edit(text: &str, path: &Path, keys: &[(&str, String)]) -> Result<String, EditError> {
    let file = path.display().to_string();
    let out = with_values(text, keys).map_err(|path| EditError::Missing { file, path })?;
    Config::parse(&out, path).map_err(|err| EditError::Invalid {
        keys: keys.iter().map(|(k, _)| *k).collect::<Vec<_>>().join(", "),
        err,
    })?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file another YAML tool wrote: block sequences, their items at the key's indentation
    /// or deeper, no comments.
    #[test]
    fn a_block_sequence_is_replaced_with_its_items_at_any_indentation() {
        let text = "stage:\n  geometry:\n    rail_axis:\n    - 1.0\n    - 0.0\n    rail_zero_m: 0.65\n    up:\n      - 0\n      - 1\n    mount: [0, 0]\n";
        let out = with_values(
            text,
            &[
                ("stage.geometry.rail_axis", "[0.9, 0.1]".into()),
                ("stage.geometry.up", "[1, 0]".into()),
            ],
        )
        .unwrap();
        assert_eq!(
            out,
            "stage:\n  geometry:\n    rail_axis: [0.9, 0.1]\n    rail_zero_m: 0.65\n    up: [1, 0]\n    mount: [0, 0]\n"
        );
    }

    #[test]
    fn only_the_value_changes_and_the_comment_keeps_its_column() {
        let text = "# top\nestimator:\n  sigma_pixel: 0.7      # face-on\n  other: 1\nrun:\n  sigma_pixel: 9\n";
        let out = with_values(text, &[("estimator.sigma_pixel", "0.1234".into())]).unwrap();
        assert_eq!(
            out,
            "# top\nestimator:\n  sigma_pixel: 0.1234   # face-on\n  other: 1\nrun:\n  sigma_pixel: 9\n"
        );
        assert_eq!(
            with_values(text, &[("estimator.missing", "1".into())]),
            Err("estimator.missing".into())
        );
    }

    #[test]
    fn a_nested_key_is_found_by_its_whole_path_and_inside_an_inline_mapping() {
        let text =
            "stage:\n  rail:\n    backlash: 0.0001   # rail\n  turntable:\n    backlash: 0.002\n\
                    estimator:\n  repeat: { on: true, bias: 0.135, list: [1, 2] }  # held\n";
        let out = with_values(
            text,
            &[("stage.turntable.backlash", "0.003".into()), ("stage.rail.backlash", "0.5".into())],
        )
        .unwrap();
        assert_eq!(
            out,
            "stage:\n  rail:\n    backlash: 0.5      # rail\n  turntable:\n    backlash: 0.003\n\
             estimator:\n  repeat: { on: true, bias: 0.135, list: [1, 2] }  # held\n"
        );
        let out = with_values(
            text,
            &[("estimator.repeat.bias", "0.2".into()), ("estimator.repeat.list", "[3]".into())],
        )
        .unwrap();
        let (before, after) = (text.lines().last().unwrap(), out.lines().last().unwrap());
        assert!(after.starts_with("  repeat: { on: true, bias: 0.2, list: [3] }  "), "{out}");
        assert_eq!(after.find('#'), before.find('#'), "the comment keeps its column");
        // A block mapping replaced by a value takes its lines with it; the next key stays.
        let out = with_values(text, &[("stage.rail", "null".into())]).unwrap();
        assert!(
            out.starts_with("stage:\n  rail: null\n  turntable:\n    backlash: 0.002\n"),
            "{out}"
        );
        // The whole path, never its last key elsewhere.
        assert_eq!(
            with_values(text, &[("stage.backlash", "1".into())]),
            Err("stage.backlash".into())
        );
        assert_eq!(
            with_values(text, &[("estimator.repeat.missing", "1".into())]),
            Err("estimator.repeat.missing".into())
        );
    }
}

#[cfg(test)]
mod shipped {
    use super::*;

    /// A copy of the shipped config.yaml in a directory of its own (kept while the guard
    /// lives), and its text.
    fn shipped_copy() -> (tempfile::TempDir, std::path::PathBuf, String) {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("config.yaml");
        let shipped = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml"),
        )
        .unwrap();
        std::fs::write(&path, &shipped).unwrap();
        (tmp, path, shipped)
    }

    #[test]
    fn writing_sigma_pixel_into_the_shipped_config_touches_that_value_only() {
        let (_tmp, path, shipped) = shipped_copy();
        set_in_place(&path, &[("estimator.sigma_pixel", "0.1234".into())]).unwrap();
        let after = std::fs::read_to_string(&path).unwrap();
        let changed: Vec<(&str, &str)> =
            shipped.lines().zip(after.lines()).filter(|(a, b)| a != b).collect();
        assert_eq!(changed.len(), 1, "{changed:?}");
        assert!(
            changed[0].1.trim_start().starts_with("sigma_pixel: 0.1234")
                && changed[0].1.contains("# measure it"),
            "{changed:?}"
        );
        assert_eq!(Config::load(&path).unwrap().estimator.sigma_pixel, 0.1234);
        // An edit that would make the file invalid leaves it alone.
        let e = set_in_place(&path, &[("estimator.sigma_pixel", "-1".into())]).unwrap_err();
        assert!(matches!(e, EditError::Invalid { .. }), "{e}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), after);
    }

    #[test]
    fn the_shipped_as_built_rig_can_be_set_perfect() {
        let (_tmp, path, shipped) = shipped_copy();
        assert!(Config::load(&path).unwrap().simulator.as_built.is_some());
        set_in_place(&path, &[("simulator.as_built", "null".into())]).unwrap();
        let after = std::fs::read_to_string(&path).unwrap();
        assert!(Config::load(&path).unwrap().simulator.as_built.is_none());
        // The block's lines went with it, nothing else.
        let gone = shipped.lines().count() - after.lines().count();
        assert!((1..=12).contains(&gone), "{gone} lines removed");
        assert!(after.contains("  as_built: null"), "{after}");
    }

    /// Every key the shipped file spells out, at every depth, down to an inline mapping's
    /// entries (a value spread over lines would be out of `config set`'s reach).
    #[test]
    fn every_key_of_the_shipped_config_can_be_set() {
        let (_tmp, _path, shipped) = shipped_copy();
        let yaml: serde_yaml_ng::Value = serde_yaml_ng::from_str(&shipped).unwrap();
        fn paths(v: &serde_yaml_ng::Value, at: String, out: &mut Vec<String>) {
            if let serde_yaml_ng::Value::Mapping(m) = v {
                for (k, v) in m {
                    let key = k.as_str().unwrap().to_string();
                    let path = if at.is_empty() { key } else { format!("{at}.{key}") };
                    paths(v, path.clone(), out);
                    out.push(path);
                }
            }
        }
        let mut all = Vec::new();
        paths(&yaml, String::new(), &mut all);
        assert!(all.len() > 200, "{} keys", all.len());
        let unreachable: Vec<&String> = all
            .iter()
            .filter(|k| with_values(&shipped, &[(k.as_str(), "0".to_string())]).is_err())
            .collect();
        assert!(unreachable.is_empty(), "config set cannot reach {unreachable:?}");
    }
}
