//! Which part of a batch this process does: `--shard i/n`, or the scheduler's array index
//! (Slurm job arrays, Kubernetes Indexed Jobs; DESIGN.md §11 "Batch").
//!
//! Shards are independent processes that never talk to each other: each plans the whole batch
//! from the same inputs and takes the entries whose rank, in the sorted list of identities, is
//! `i` modulo `n`. Every entry is thus done by exactly one shard, whatever the order in which
//! the shards start or the host they run on.

use std::fmt;
use std::str::FromStr;

/// Shard `index` of `count` (0-based).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// This shard (0 ≤ index < count).
    pub index: usize,
    /// Number of shards.
    pub count: usize,
}

impl Shard {
    /// The whole batch in one process.
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    /// True when the entry of rank `rank` (in the sorted identities) is this shard's.
    pub fn owns(&self, rank: usize) -> bool {
        rank % self.count == self.index
    }

    /// The shard a scheduler's environment names: Slurm's `SLURM_ARRAY_TASK_ID` −
    /// `SLURM_ARRAY_TASK_MIN` of `SLURM_ARRAY_TASK_COUNT` (so `--array=1-4` works), or a
    /// Kubernetes Indexed Job's `JOB_COMPLETION_INDEX` of `shards` (the job's `completions`,
    /// which Kubernetes does not export). `None` outside a job array.
    ///
    /// # Errors
    /// A variable that is set but not a number, an index outside the count.
    pub fn from_env(
        get: impl Fn(&str) -> Option<String>,
        shards: Option<usize>,
    ) -> Result<Option<Shard>, String> {
        let num = |name: &str| -> Result<Option<usize>, String> {
            get(name)
                .map(|v| {
                    v.trim()
                        .parse::<usize>()
                        .map_err(|_| format!("{name} = {v:?} is not a number"))
                })
                .transpose()
        };
        if let Some(id) = num("SLURM_ARRAY_TASK_ID")? {
            let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            let count = num("SLURM_ARRAY_TASK_COUNT")?
                .ok_or("SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT is not")?;
            let index = id.checked_sub(min).ok_or_else(|| {
                format!("SLURM_ARRAY_TASK_ID {id} is below SLURM_ARRAY_TASK_MIN {min}")
            })?;
            return Shard::new(index, count).map(Some);
        }
        if let Some(index) = num("JOB_COMPLETION_INDEX")? {
            let count = shards.ok_or(
                "JOB_COMPLETION_INDEX is set (a Kubernetes Indexed Job): give --shards N, the \
                 job's completions",
            )?;
            return Shard::new(index, count).map(Some);
        }
        Ok(None)
    }

    /// Shard `index` of `count`.
    ///
    /// # Errors
    /// `count` = 0 or `index` ≥ `count`.
    pub fn new(index: usize, count: usize) -> Result<Shard, String> {
        if count == 0 {
            return Err("a batch has at least one shard".into());
        }
        if index >= count {
            return Err(format!(
                "shard {index} of {count}: shards are numbered 0 to {}",
                count - 1
            ));
        }
        Ok(Shard { index, count })
    }
}

impl FromStr for Shard {
    type Err = String;

    fn from_str(s: &str) -> Result<Shard, String> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("{s:?}: a shard is written i/n, e.g. 0/4"))?;
        let p = |x: &str| {
            x.trim()
                .parse::<usize>()
                .map_err(|_| format!("{s:?}: a shard is written i/n, e.g. 0/4"))
        };
        Shard::new(p(i)?, p(n)?)
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn env(vars: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let m: HashMap<String, String> = vars
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        move |k| m.get(k).cloned()
    }

    #[test]
    fn shards_partition_every_rank_once() {
        for count in 1..6 {
            for rank in 0..50 {
                let owners = (0..count)
                    .filter(|&i| Shard::new(i, count).unwrap().owns(rank))
                    .count();
                assert_eq!(owners, 1);
            }
        }
        assert_eq!(
            "1/4".parse::<Shard>().unwrap(),
            Shard { index: 1, count: 4 }
        );
        for bad in ["4/4", "1", "a/2", "0/0", "-1/2"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn scheduler_environments() {
        let slurm = env(&[
            ("SLURM_ARRAY_TASK_ID", "3"),
            ("SLURM_ARRAY_TASK_MIN", "1"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
        ]);
        assert_eq!(
            Shard::from_env(slurm, None).unwrap(),
            Some(Shard { index: 2, count: 4 })
        );
        let k8s = env(&[("JOB_COMPLETION_INDEX", "0")]);
        assert!(Shard::from_env(&k8s, None)
            .unwrap_err()
            .contains("--shards"));
        assert_eq!(
            Shard::from_env(&k8s, Some(3)).unwrap(),
            Some(Shard { index: 0, count: 3 })
        );
        assert_eq!(Shard::from_env(env(&[]), Some(3)).unwrap(), None);
        let bad = env(&[
            ("SLURM_ARRAY_TASK_ID", "x"),
            ("SLURM_ARRAY_TASK_COUNT", "2"),
        ]);
        assert!(Shard::from_env(bad, None).is_err());
    }
}
