//! The end-to-end golden cases (`tools/make_e2e_fixtures.py`, tests/fixtures/e2e_<family>/):
//! camera PNGs, tasks and the state in robot units, LeRobot's noise and its actions in robot units.

use std::path::{Path, PathBuf};

use acg::pipeline::{CameraFrames, Image, RawObservation, Task};
use safetensors::{Dtype, SafeTensors};

pub fn e2e_dir(family: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(format!("e2e_{family}"))
}

pub struct E2eCase {
    pub family: String,
    pub name: String,
    /// The saved-policy folder.
    pub folder: PathBuf,
    pub tasks: Vec<String>,
    /// The cameras given, in the order given (not necessarily the policy's).
    pub cameras: Vec<String>,
    /// Per camera (h, w) of its raw frames.
    pub raw_sizes: Vec<(usize, usize)>,
    pub batch: usize,
    pub state_dim: usize,
    pub action_dim: usize,
    pub steps: usize,
    pub acg_scale: f32,
    pub acg_blocks: Vec<usize>,
    /// The task is longer than the tokenizer's max_length: LeRobot truncates it.
    pub truncate_task: bool,
    /// `[B, state_dim]` robot units.
    pub state: Vec<f32>,
    /// `[B, T, max_action_dim]`, `[B, T]` for `noise_shape`.
    pub noise: Vec<f32>,
    pub noise_shape: Vec<usize>,
    /// `[B, T, action_dim]` robot units.
    pub actions: Vec<f32>,
    pub actions_acg: Vec<f32>,
}

impl E2eCase {
    /// The PNG of camera `cam`, item `b`.
    pub fn png(&self, cam: &str, b: usize) -> PathBuf {
        e2e_dir(&self.family).join("png").join(format!("{}.{cam}.{b}.png", self.name))
    }

    /// The raw observation as a user gives it: the PNGs decoded, the tasks as text, the state.
    pub fn raw(&self) -> RawObservation<'static> {
        let cameras = self
            .cameras
            .iter()
            .zip(&self.raw_sizes)
            .map(|(c, &(h, w))| {
                let frames: Vec<Image<'static>> = (0..self.batch)
                    .map(|b| {
                        let img = Image::from_png(&self.png(c, b)).unwrap();
                        assert_eq!((img.height, img.width), (h, w), "{}: {c} frame size", self.name);
                        img
                    })
                    .collect();
                CameraFrames { name: c.clone(), frames, padding: None }
            })
            .collect();
        RawObservation {
            batch: self.batch,
            cameras,
            task: Task::Text(self.tasks.clone()),
            state: Some(self.state.clone()),
        }
    }
}

pub fn e2e_cases(family: &str) -> Vec<E2eCase> {
    let dir = e2e_dir(family);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json")).unwrap()).unwrap();
    let bytes = std::fs::read(dir.join("cases.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let f32s = |n: &str| -> (Vec<f32>, Vec<usize>) {
        let v = st.tensor(n).unwrap_or_else(|_| panic!("fixture tensor {n}"));
        assert_eq!(v.dtype(), Dtype::F32, "{n}");
        (
            v.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect(),
            v.shape().to_vec(),
        )
    };
    let usize_of = |v: &serde_json::Value| v.as_u64().unwrap() as usize;
    meta.as_array()
        .unwrap()
        .iter()
        .map(|c| {
            let name = c["name"].as_str().unwrap().to_string();
            let t = |k: &str| format!("{name}.{k}");
            let cameras: Vec<String> =
                c["cameras"].as_array().unwrap().iter().map(|x| x.as_str().unwrap().to_string()).collect();
            let raw_sizes = cameras
                .iter()
                .map(|cam| {
                    let s = c["raw_sizes"][cam].as_array().unwrap();
                    (usize_of(&s[0]), usize_of(&s[1]))
                })
                .collect();
            let (noise, noise_shape) = f32s(&t("noise"));
            E2eCase {
                family: family.to_string(),
                folder: Path::new(env!("CARGO_MANIFEST_DIR")).join(c["folder"].as_str().unwrap()),
                tasks: c["tasks"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_str().unwrap().to_string())
                    .collect(),
                cameras,
                raw_sizes,
                batch: usize_of(&c["batch"]),
                state_dim: usize_of(&c["state_dim"]),
                action_dim: usize_of(&c["action_dim"]),
                steps: usize_of(&c["steps"]),
                acg_scale: c["acg"]["scale"].as_f64().unwrap() as f32,
                acg_blocks: c["acg"]["blocks"].as_array().unwrap().iter().map(usize_of).collect(),
                truncate_task: c["truncate_task"].as_bool().unwrap(),
                state: f32s(&t("state")).0,
                noise,
                noise_shape,
                actions: f32s(&t("actions")).0,
                actions_acg: f32s(&t("actions_acg")).0,
                name,
            }
        })
        .collect()
}
