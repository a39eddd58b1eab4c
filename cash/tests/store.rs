//! The policy store on disk: survives reopening, writes atomically, reports and skips what is
//! damaged, refuses what is invalid without changing anything.

use std::collections::HashMap;
use std::path::Path;

use cash::policy::{CachedPolicy, NetworkKind};
use cash::store::{Entry, Store, StoreError};
use cash_model::{Device, Tensor};

const KIND: NetworkKind = NetworkKind::Tabular {
    states: 3,
    actions: 2,
};

fn entry(name: &str) -> Entry {
    let layout_hash = CachedPolicy::untrained(&KIND).unwrap().layout().hash();
    Entry::new(name, "gridworld", "test", KIND, layout_hash)
}

fn table(values: [f32; 6]) -> HashMap<String, Tensor> {
    let t = Tensor::from_slice(&values, (3, 2), &Device::Cpu).unwrap();
    HashMap::from([("q".to_owned(), t)])
}

fn q_of(store: &Store, id: u64) -> Vec<f64> {
    let mut out = Vec::new();
    store
        .get(id)
        .unwrap()
        .1
        .q_values(&[1.0], &[0.0, 1.0], 2, 0.0, &mut out)
        .unwrap();
    out
}

/// Inserts "a" (Q rising with the index) and "b" (falling); their ids.
fn insert_two(store: &mut Store) -> (u64, u64) {
    let a = store.insert(entry("a"), table([0., 1., 2., 3., 4., 5.]));
    let b = store.insert(entry("b"), table([5., 4., 3., 2., 1., 0.]));
    (a.unwrap(), b.unwrap())
}

fn open(dir: &Path) -> (Store, Vec<StoreError>) {
    Store::open(dir).unwrap()
}

#[test]
fn policies_survive_reopening_and_removal_is_durable() {
    let dir = tempfile::tempdir().unwrap();
    let (mut store, skipped) = open(dir.path());
    assert!(skipped.is_empty());
    let (a, b) = insert_two(&mut store);
    assert_eq!((a, b), (1, 2), "ids from 1; 0 is the online policy");
    drop(store);

    let (mut store, skipped) = open(dir.path());
    assert!(skipped.is_empty(), "{skipped:?}");
    let names: Vec<_> = store.entries().map(|e| e.name.clone()).collect();
    assert_eq!(names, ["a", "b"]);
    assert_eq!(q_of(&store, a), [2.0, 3.0]);
    assert_eq!(q_of(&store, b), [3.0, 2.0]);
    assert_eq!(store.remove(a).unwrap().name, "a");
    assert!(matches!(store.remove(a), Err(StoreError::UnknownId(1))));
    drop(store);

    let (store, skipped) = open(dir.path());
    assert!(skipped.is_empty(), "{skipped:?}");
    assert_eq!(store.entries().map(|e| e.id).collect::<Vec<_>>(), [b]);
    assert!(store.get(a).is_err());
}

#[test]
fn only_the_network_s_own_tensors_are_stored() {
    let dir = tempfile::tempdir().unwrap();
    let (mut store, _) = open(dir.path());
    let mut tensors = table([0., 1., 2., 3., 4., 5.]);
    let moments = Tensor::from_slice(&[7.0f32; 4], 4, &Device::Cpu).unwrap();
    tensors.insert("adam.m.q".to_owned(), moments);
    let id = store.insert(entry("a"), tensors).unwrap();
    drop(store);
    let file = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .unwrap();
    let stored = cash_model::checkpoint::load(&file).unwrap();
    let names: Vec<_> = stored.tensors.keys().cloned().collect();
    assert_eq!(names, ["q"], "the optimiser's moments left out");
    let (store, skipped) = open(dir.path());
    assert!(skipped.is_empty(), "{skipped:?}");
    assert_eq!(q_of(&store, id), [2.0, 3.0]);
}

#[test]
fn a_damaged_entry_is_reported_and_skipped_the_others_served() {
    let dir = tempfile::tempdir().unwrap();
    let (mut store, _) = open(dir.path());
    let (a, b) = insert_two(&mut store);
    drop(store);
    let file = dir.path().join(format!("policy-{a:010}.safetensors"));
    let mut bytes = std::fs::read(&file).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x10;
    std::fs::write(&file, &bytes).unwrap();

    let (store, skipped) = open(dir.path());
    assert_eq!(skipped.len(), 1, "{skipped:?}");
    let message = skipped[0].to_string();
    assert!(
        message.contains("entry 1 (a) skipped") && message.contains("checksum"),
        "{message}"
    );
    assert_eq!(store.entries().map(|e| e.id).collect::<Vec<_>>(), [b]);
    assert_eq!(q_of(&store, b), [3.0, 2.0]);

    // A missing file is the same: reported, skipped.
    std::fs::remove_file(dir.path().join(format!("policy-{b:010}.safetensors"))).unwrap();
    let (store, skipped) = open(dir.path());
    assert_eq!(store.entries().count(), 0);
    assert_eq!(skipped.len(), 2);
}

#[test]
fn a_write_killed_midway_leaves_the_store_as_it_was() {
    let dir = tempfile::tempdir().unwrap();
    let (mut store, _) = open(dir.path());
    store
        .insert(entry("a"), table([0., 1., 2., 3., 4., 5.]))
        .unwrap();
    let index = std::fs::read(dir.path().join("index.json")).unwrap();
    drop(store);
    // Killed while writing the next index: only its temporary file is half written.
    std::fs::write(dir.path().join("index.tmp"), &index[..index.len() / 2]).unwrap();
    // Killed after writing a policy file, before the index named it.
    let orphan = dir.path().join("policy-0000000002.safetensors");
    std::fs::copy(dir.path().join("policy-0000000001.safetensors"), &orphan).unwrap();

    let (mut store, skipped) = open(dir.path());
    assert_eq!(
        store.entries().map(|e| e.name.clone()).collect::<Vec<_>>(),
        ["a"]
    );
    assert_eq!(skipped.len(), 1);
    assert!(
        matches!(&skipped[0], StoreError::Orphan { path } if path.ends_with("policy-0000000002.safetensors"))
    );
    // The next insert takes the orphan's place; what it writes is what is served.
    let id = store.insert(entry("b"), table([9.; 6])).unwrap();
    assert_eq!(id, 2);
    drop(store);
    let (store, skipped) = open(dir.path());
    assert!(skipped.is_empty(), "{skipped:?}");
    assert_eq!(q_of(&store, 2), [9.0, 9.0]);
}

#[test]
fn invalid_policies_are_refused_by_name_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let (mut store, _) = open(dir.path());
    let cases = [
        (
            entry("nan"),
            table([0., f32::NAN, 2., 3., 4., 5.]),
            "not finite",
        ),
        (
            entry("shape"),
            HashMap::from([(
                "q".to_owned(),
                Tensor::zeros((2, 3), cash_model::DType::F32, &Device::Cpu).unwrap(),
            )]),
            "shape [2, 3], expected [3, 2]",
        ),
        (entry("missing"), HashMap::new(), "tensor q missing"),
        (
            Entry {
                layout_hash: 7,
                ..entry("hash")
            },
            table([0.; 6]),
            "layout hash 0x7",
        ),
    ];
    for (e, tensors, expected) in cases {
        let name = e.name.clone();
        let err = store.insert(e, tensors).unwrap_err().to_string();
        assert!(err.contains(&name) && err.contains(expected), "{err}");
    }
    assert_eq!(store.entries().count(), 0);
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        0,
        "no file written"
    );
}

#[test]
fn a_corrupt_index_is_an_error_that_names_it() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("index.json"), b"{\"format\": \"cash-rl-po").unwrap();
    let err = Store::open(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("index.json") && err.contains("corrupt index"),
        "{err}"
    );
}
