//! The JSON-lines metadata of LeRobot v2.1 datasets (lerobot < 0.4): `meta/tasks.jsonl`
//! (`{"task_index": 0, "task": "..."}` per line) and `meta/episodes.jsonl`
//! (`{"episode_index": 0, "tasks": [...], "length": 7}` per line). Every error names the
//! file, the line and the key.

use std::path::Path;

use serde_json::Value;

use super::kind;
use crate::error::{missing_or_io, DataError, Result};

/// The non-empty lines of `path`, parsed, each with its line number (from 1).
fn json_lines(path: &Path, what: &str) -> Result<Vec<(usize, serde_json::Map<String, Value>)>> {
    let text = std::fs::read_to_string(path).map_err(missing_or_io(path, what))?;
    let mut rows = Vec::new();
    for (n, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let value: Value = serde_json::from_str(line).map_err(|e| {
            DataError::invalid(
                path,
                format!("line {}", n + 1),
                "a JSON object",
                e.to_string(),
            )
        })?;
        match value {
            Value::Object(obj) => rows.push((n + 1, obj)),
            other => {
                return Err(DataError::invalid(
                    path,
                    format!("line {}", n + 1),
                    "a JSON object",
                    kind(&other),
                ))
            }
        }
    }
    Ok(rows)
}

/// Key `key` of line `line` as a non-negative integer.
fn uint(path: &Path, line: usize, obj: &serde_json::Map<String, Value>, key: &str) -> Result<i64> {
    let v = obj.get(key).ok_or_else(|| DataError::MissingKey {
        path: path.to_path_buf(),
        key: format!("line {line}: {key}"),
    })?;
    v.as_u64()
        .and_then(|u| i64::try_from(u).ok())
        .ok_or_else(|| {
            DataError::invalid(
                path,
                format!("line {line}: {key}"),
                "a non-negative integer",
                v.to_string(),
            )
        })
}

/// `meta/tasks.jsonl`: `(task_index, task)` per line.
pub(super) fn read_tasks(path: &Path) -> Result<Vec<(i64, String)>> {
    let mut pairs = Vec::new();
    for (line, obj) in json_lines(path, "the task list of a v2.1 dataset")? {
        let index = uint(path, line, &obj, "task_index")?;
        let task = obj.get("task").and_then(Value::as_str).ok_or_else(|| {
            DataError::invalid(
                path,
                format!("line {line}: task"),
                "a string",
                obj.get("task").map_or("nothing".into(), kind),
            )
        })?;
        pairs.push((index, task.to_string()));
    }
    Ok(pairs)
}

/// One line of `meta/episodes.jsonl`.
pub(super) struct Episode {
    pub(super) index: i64,
    pub(super) tasks: Vec<String>,
    pub(super) length: i64,
}

/// `meta/episodes.jsonl`, line by line.
pub(super) fn read_episodes(path: &Path) -> Result<Vec<Episode>> {
    let mut episodes = Vec::new();
    for (line, obj) in json_lines(path, "the episode list of a v2.1 dataset")? {
        let tasks = match obj.get("tasks") {
            None => Vec::new(),
            Some(Value::Array(items)) => items
                .iter()
                .filter_map(Value::as_str)
                .map(String::from)
                .collect(),
            Some(other) => {
                return Err(DataError::invalid(
                    path,
                    format!("line {line}: tasks"),
                    "a list of strings",
                    kind(other),
                ))
            }
        };
        episodes.push(Episode {
            index: uint(path, line, &obj, "episode_index")?,
            tasks,
            length: uint(path, line, &obj, "length")?,
        });
    }
    Ok(episodes)
}
