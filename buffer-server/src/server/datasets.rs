//! Datasets: opened (checked against their `meta.json`, the producing run and the record
//! layout), listed, overlaid, and synced at the end.
use super::*;
use crate::index::SegmentDamage;

impl BufferServer {
    /// Opens the dataset folder `name` (creating it with `fresh` metadata if given and absent),
    /// truncating a torn tail and indexing what it holds. Returns false if it does not exist and
    /// no `fresh` metadata was given.
    pub(super) fn open_dataset(&mut self, name: &str, fresh: Option<DatasetMeta>) -> Result<bool, ServerError> {
        let dir = self.datasets_dir().join(name);
        let Some(mut meta) = self.load_or_create(&dir, fresh)? else { return Ok(false) };
        let new_segment = self.config.buffer.on_damage == "new_segment";
        let (index, damaged, unindexed) = Index::load_checked(&dir)?;
        refuse_damage(name, &dir, &meta, &index, &damaged, new_segment)?;
        // Nothing is written before the checks above: a refused dataset stays as it was.
        let (mut writer, report) = DatasetWriter::open_with(&dir, self.config.buffer.chunk_steps, self.config.buffer.fsync, new_segment)?;
        writer.set_segment_bytes(self.config.buffer.segment_kib * 1024);
        let next_seq = continued_seqs(name, &index, &meta);
        tracing::info!(
            dataset = name,
            torn = report.torn_tail_bytes,
            stored = index.len,
            index_files_read = unindexed.read,
            segments_scanned = unindexed.scanned() + 1,
            "opened dataset"
        );
        unindexed.write();
        let mut maps = SegmentMaps::new(&dir);
        check_identity(&dir, name, &meta, &index, &mut maps, &self.config.experiment.run_dir, &self.transport.namespace().to_string())?;
        self.metrics.dataset_steps.with_label_values(&[name]).set(index.len as i64);
        // The segments are the truth: counts a killed server did not get to save are corrected here.
        let stale = (meta.steps, meta.episodes) != (index.len, index.episodes);
        (meta.steps, meta.episodes) = (index.len, index.episodes);
        let mut ds = Dataset { dir, meta, writer, next_seq, index, maps, meta_saved: Instant::now() };
        if stale {
            ds.save_meta()?;
        }
        self.datasets.insert(name.to_owned(), ds);
        Ok(true)
    }

    /// The metadata of the dataset folder `dir`; where it has none, the folder is created with
    /// `fresh` (`None` if no `fresh` was given). Segments without metadata are refused if they hold
    /// records, and removed if they hold none (a folder an older version left half-created).
    fn load_or_create(&self, dir: &std::path::Path, fresh: Option<DatasetMeta>) -> Result<Option<DatasetMeta>, ServerError> {
        if let Some(meta) = DatasetMeta::load(dir)? {
            return Ok(Some(meta));
        }
        match crate::store::orphaned_segments(dir)? {
            Some(records) if records > 0 => {
                return Err(StoreError::Meta {
                    path: dir.join("meta.json"),
                    detail: format!(
                        "missing, but the folder's segments hold {records} records: the dataset is damaged and is not used; \
                         restore its meta.json (e.g. from a backup), or move the folder out of {} to start a new dataset of that name",
                        self.datasets_dir().display()
                    ),
                }
                .into());
            }
            // A folder an older version left half-created holds no records.
            Some(_) => std::fs::remove_dir_all(dir).map_err(|source| StoreError::Io { path: dir.to_owned(), source })?,
            None => {}
        }
        let Some(fresh) = fresh else { return Ok(None) };
        crate::store::create_dataset(dir, &fresh)?;
        Ok(Some(fresh))
    }

    /// Datasets under the run folder (on disk or open) whose metadata passes `keep`, sorted.
    pub(super) fn dataset_names(&self, keep: impl Fn(&DatasetMeta) -> bool) -> Result<Vec<String>, ServerError> {
        let mut names: Vec<String> = self.datasets.iter().filter(|(_, d)| keep(&d.meta)).map(|(n, _)| n.clone()).collect();
        if let Ok(entries) = std::fs::read_dir(self.datasets_dir()) {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if valid_name(&name) && !self.datasets.contains_key(&name) && DatasetMeta::load(&e.path()).ok().flatten().is_some_and(|m| keep(&m)) {
                    names.push(name);
                }
            }
        }
        names.sort();
        Ok(names)
    }

    /// Opens the overlay of a `with_overlay` view on `base`; `Some(why)` if it cannot be one.
    pub(super) fn check_overlay(&mut self, base: &str, overlay: &str) -> Result<Option<String>, ServerError> {
        let base_meta = self.datasets[base].meta.clone();
        let fits = |m: &DatasetMeta| same_data(m, &base_meta) && m.name != base;
        if overlay == base {
            let valid = self.dataset_names(fits)?;
            return Ok(Some(format!(
                "view \"with_overlay:{overlay}\": the overlay must be another dataset than the base {base:?}; datasets that can overlay it: {valid:?}"
            )));
        }
        if !valid_name(overlay) || (!self.datasets.contains_key(overlay) && !self.open_dataset(overlay, None)?) {
            let valid = self.dataset_names(fits)?;
            return Ok(Some(format!(
                "overlay dataset {overlay:?} (view \"with_overlay:{overlay}\") does not exist under {}; datasets that can overlay {base:?} (same env, specs and render): {valid:?}",
                self.datasets_dir().display()
            )));
        }
        let m = &self.datasets[overlay].meta;
        if !same_data(m, &base_meta) {
            let valid = self.dataset_names(fits)?;
            return Ok(Some(format!(
                "overlay dataset {overlay:?} holds {} {:?} {:?} (render {:?}) but {base:?} holds {} {:?} {:?} (render {:?}); datasets that can overlay {base:?}: {valid:?}",
                m.env, m.obs, m.action, m.render, base_meta.env, base_meta.obs, base_meta.action, base_meta.render
            )));
        }
        Ok(None)
    }

    /// Writes the producing regime into a dataset's metadata (the first one stays; a second
    /// regime storing into the same dataset is logged).
    pub(super) fn record_regime(&mut self, dataset: &str, regime: proto::regime::Regime) -> Result<(), ServerError> {
        let Some(ds) = self.datasets.get_mut(dataset) else { return Ok(()) };
        match &ds.meta.regime {
            None => {
                ds.meta.regime = Some(regime);
                ds.meta.save(&ds.dir)?;
            }
            Some(r) if *r != regime => {
                tracing::warn!(dataset, first = %r, now = %regime, "a second regime stores into this dataset; the metadata keeps the first")
            }
            Some(_) => {}
        }
        Ok(())
    }

    pub(super) fn sync_all(&mut self) -> Result<(), ServerError> {
        let names: Vec<String> = self.datasets.keys().cloned().collect();
        for name in names {
            let durable = self.config.buffer.fsync != FsyncPolicy::Never;
            self.write_chunk(&name, durable)?;
            self.datasets.get_mut(&name).expect("listed above").save_meta()?;
        }
        Ok(())
    }
}

/// Refuses a dataset with damage in its segments (`damaged`, from its index) or fewer steps in them
/// than its `meta.json` counted; with `new_segment` (`buffer.on_damage = "new_segment"`) the loss
/// is logged and the dataset is used as it is.
fn refuse_damage(name: &str, dir: &std::path::Path, meta: &DatasetMeta, index: &Index, damaged: &[SegmentDamage], new_segment: bool) -> Result<(), StoreError> {
    if let Some((path, damage)) = damaged.first().filter(|_| !new_segment) {
        return Err(StoreError::Damaged { path: path.clone(), detail: crate::store::describe_damage(damage) });
    }
    if index.len < meta.steps {
        // Steps its meta.json counted are not in the segments (a segment deleted or emptied, or
        // damaged): loss is never taken for a clean dataset.
        let detail = format!(
            "meta.json counted {} steps, the segments hold {} ({} missing: a segment deleted, emptied or damaged)",
            meta.steps,
            index.len,
            meta.steps - index.len
        );
        if !new_segment {
            return Err(StoreError::Meta {
                path: dir.join("meta.json"),
                detail: format!(
                    "{detail}; the dataset is not used: restore the segments, or set buffer.on_damage = \"new_segment\" to go on with what is there"
                ),
            });
        }
        tracing::error!(dataset = name, %detail, "going on with what the segments hold (buffer.on_damage = new_segment)");
    }
    Ok(())
}

/// The next sequence number of every slot: one past its last stored step, and never below its
/// high-water mark in `meta.json` (steps lost from the segments become a gap).
fn continued_seqs(name: &str, index: &Index, meta: &DatasetMeta) -> HashMap<(u16, u32), u64> {
    let mut next_seq = HashMap::new();
    for (s, key) in index.streams.iter().enumerate() {
        let n = index.stream_len(s);
        if n > 0 {
            next_seq.insert(*key, index.seq(s, n - 1) + 1);
        }
    }
    // Never below what was stored before (steps lost from the segments become a gap).
    for (key, &high) in &meta.next_seq {
        let Some((source, slot)) = crate::store::parse_slot_key(key) else { continue };
        let e = next_seq.entry((source, slot)).or_insert(0);
        if *e < high {
            tracing::warn!(dataset = name, source, slot, stored = *e, before = high, "slot continues from its earlier high-water mark: steps are missing");
            *e = high;
        }
    }
    next_seq
}

/// Whether two datasets hold the same kind of data (env, specs and, for images, render preset), so
/// one can overlay the other.
fn same_data(a: &DatasetMeta, b: &DatasetMeta) -> bool {
    let images = matches!(a.obs, ObsSpec::Image { .. });
    a.env == b.env && a.obs == b.obs && a.action == b.action && (!images || a.render == b.render)
}

/// Refuses a `meta.json` that is not this dataset's: another dataset's name, another live run's
/// folder, or a layout (observation, action, producers) that the stored records do not have. The
/// first and last record of every segment are read; nothing is written.
fn check_identity(
    dir: &std::path::Path,
    name: &str,
    meta: &DatasetMeta,
    index: &Index,
    maps: &mut SegmentMaps,
    run_dir: &std::path::Path,
    namespace: &str,
) -> Result<(), StoreError> {
    let path = dir.join("meta.json");
    let refuse = |detail: String| {
        Err(StoreError::Meta {
            path: path.clone(),
            detail: format!(
                "{detail}: this meta.json is not this dataset's; restore the dataset's own meta.json, or move the folder out of the datasets folder"
            ),
        })
    };
    if meta.name != name {
        return refuse(format!("names dataset {:?}, but the folder is {name:?}", meta.name));
    }
    // A folder moved with its run keeps its old path in meta.json, which then no longer exists;
    // a path that exists and is another run's is a copied meta.json.
    let theirs = std::path::Path::new(&meta.run.run_dir);
    let other_run = meta.run.namespace != "import"
        && !meta.run.run_dir.is_empty()
        && meta.run.namespace != namespace
        && theirs.is_dir()
        && std::fs::canonicalize(theirs).ok() != std::fs::canonicalize(run_dir).ok();
    if other_run {
        return refuse(format!(
            "was written by run {} (namespace {:?}), which exists and is not this run {}",
            meta.run.run_dir,
            meta.run.namespace,
            run_dir.display()
        ));
    }
    let want = (meta.obs.kind(), meta.obs.bytes(), meta.action.kind(), meta.action.values());
    for (s, &(source, slot)) in index.streams.iter().enumerate() {
        if (source as usize) >= meta.sources.len() && index.stream_len(s) > 0 {
            return refuse(format!("lists {} producers, but records of producer {source} (slot {slot}) are stored", meta.sources.len()));
        }
    }
    // The first and last record of every segment: a segment replaced by another dataset's is
    // caught at open, not at the first batch that touches it.
    for (first, last) in index.segment_ends() {
        for loc in [first, last] {
            let step = match maps.step(loc) {
                Ok((_, step)) => step,
                Err(e) => return Err(StoreError::Meta { path: path.clone(), detail: format!("cannot read a stored record to check the layout: {e}") }),
            };
            let m = &step.meta;
            let have = (m.obs_kind, m.obs_len, m.action_kind, m.action_len);
            let index_ok = match meta.action {
                proto::control::ActionSpec::Discrete { n } => step.action().all(|a| !a.is_finite() || a < n as f32),
                proto::control::ActionSpec::Continuous { .. } => true,
            };
            if have != want || !index_ok {
                return refuse(format!(
                    "says env {} with {:?} observations and {:?} actions ({:?} of {} bytes, {:?} of {} values), but the record at segment {} offset {} \
                     holds {:?} of {} bytes and a {:?} action of {} values",
                    meta.env, meta.obs, meta.action, want.0, want.1, want.2, want.3, loc.segment, loc.offset, have.0, have.1, have.2, have.3
                ));
            }
        }
    }
    Ok(())
}
