//! Editing config.yaml in place, as a person would: the value of a key inside one top-level
//! section is replaced, and every other line (comments, blank lines, the key's own comment
//! and indentation) stays as it was. The result must still be a valid config before it
//! replaces the file.

use std::path::Path;

use super::{Config, ConfigError};

#[derive(Debug, thiserror::Error)]
pub enum EditError {
    #[error("{file}: cannot read: {err}")]
    Read { file: String, err: std::io::Error },
    #[error("{file}: no {path} line to replace")]
    Missing { file: String, path: String },
    #[error("the edited file would be invalid")]
    Invalid(#[from] ConfigError),
    #[error("writing {file}: {err}")]
    Write { file: String, err: std::io::Error },
}

/// `text` with the values of `keys` inside the top-level `section:` block replaced (the first
/// line of each key there); `Err` names the first key not found.
pub fn with_values(text: &str, section: &str, keys: &[(&str, String)]) -> Result<String, String> {
    let mut inside = false;
    let mut done = vec![false; keys.len()];
    let lines: Vec<String> = text
        .lines()
        .map(|line| {
            if !line.starts_with(' ') && !line.starts_with('#') && !line.is_empty() {
                inside = line.trim_end() == format!("{section}:");
            }
            let trimmed = line.trim_start();
            for (k, (key, value)) in keys.iter().enumerate() {
                if inside && !done[k] && trimmed.starts_with(&format!("{key}:")) {
                    done[k] = true;
                    let indent = &line[..line.len() - trimmed.len()];
                    // Keep the comment in its column where the new value leaves room.
                    let new = format!("{indent}{key}: {value}");
                    return match line.find(" #").map(|i| i + 1) {
                        Some(hash) => format!(
                            "{new}{}{}",
                            " ".repeat(hash.saturating_sub(new.len()).max(2)),
                            &line[hash..]
                        ),
                        None => new,
                    };
                }
            }
            line.to_string()
        })
        .collect();
    if let Some(k) = done.iter().position(|d| !d) {
        return Err(format!("{section}.{}", keys[k].0));
    }
    let mut out = lines.join("\n");
    if text.ends_with('\n') {
        out.push('\n');
    }
    Ok(out)
}

/// Replace the values of `keys` in `section` of the config file at `path`, checked first.
pub fn set_in_place(path: &Path, section: &str, keys: &[(&str, String)]) -> Result<(), EditError> {
    let file = path.display().to_string();
    let text =
        std::fs::read_to_string(path).map_err(|err| EditError::Read { file: file.clone(), err })?;
    let out = with_values(&text, section, keys)
        .map_err(|path| EditError::Missing { file: file.clone(), path })?;
    Config::parse(&out, path)?;
    std::fs::write(path, out).map_err(|err| EditError::Write { file, err })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_value_changes_and_the_comment_keeps_its_column() {
        let text = "# top\nestimator:\n  sigma_pixel: 0.7      # face-on\n  other: 1\nrun:\n  sigma_pixel: 9\n";
        let out = with_values(text, "estimator", &[("sigma_pixel", "0.1234".into())]).unwrap();
        assert_eq!(
            out,
            "# top\nestimator:\n  sigma_pixel: 0.1234   # face-on\n  other: 1\nrun:\n  sigma_pixel: 9\n"
        );
        assert_eq!(
            with_values(text, "estimator", &[("missing", "1".into())]),
            Err("estimator.missing".into())
        );
    }
}

#[cfg(test)]
mod shipped {
    use super::*;

    #[test]
    fn writing_sigma_pixel_into_the_shipped_config_touches_that_value_only() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("config.yaml");
        let shipped = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config.yaml"),
        )
        .unwrap();
        std::fs::write(&path, &shipped).unwrap();
        set_in_place(&path, "estimator", &[("sigma_pixel", "0.1234".into())]).unwrap();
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
        let e = set_in_place(&path, "estimator", &[("sigma_pixel", "-1".into())]).unwrap_err();
        assert!(matches!(e, EditError::Invalid(_)), "{e}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), after);
    }
}
