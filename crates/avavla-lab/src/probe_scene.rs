//! The simulator's own scenes for `avavla probe --scene sim` (see
//! `crate::probe`): each item is the first frame of a fresh episode of a fully
//! observable task (both cameras at the preset's size, the real proprio and instruction)
//! and the target is where the instruction's object (the block to pick, the button, the
//! cup) lies from the fingertip, (dx, dy) in the table plane over 0.3 m. The first
//! action the expert takes points there. With distractors the colour word is the only
//! thing that says which object that is, so this probe measures whether a preset can
//! learn the language-image conjunction the mdp tasks need; `target_only` keeps just the
//! goal's objects (no conjunction, only localisation). `reach` draws the simulator's
//! reaching scenes instead (`avavla_sim::reach`: any objects anywhere, "reach the red
//! cup"), which are not an evaluation task: the quickstart's pretrained base learns on
//! those.

use crate::probe::{ProbeBatch, Scene};
use avavla_model::{Observation, VlaConfig};
use avavla_sim::reach::reach_scene;
use avavla_sim::world::World;
use avavla_sim::{observe_world, Env, Goal, SimConfig, Suite};

use avavla_eval::closed_loop::camera_images;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Half the table's width: the offsets' scale.
const SCALE: f32 = 0.3;

/// What the probe's images show (`avavla probe --scene`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ProbeScene {
    /// One coloured square on grey; the target is its centre.
    Squares,
    /// The first frame of a fully observable simulator task; the target is the named
    /// object's offset from the fingertip.
    Sim,
    /// The same without the distractors.
    SimTargetOnly,
    /// The reaching scenes of the pretraining.
    Reach,
}

impl ProbeScene {
    /// The scene for a model of config `cfg`; `square` is the side of `Squares`' square.
    pub fn build(
        self,
        cfg: &VlaConfig,
        square: usize,
    ) -> avavla_train::Result<Box<dyn crate::probe::Scene>> {
        Ok(match self {
            ProbeScene::Squares => Box::new(crate::probe::Squares::new(cfg, square)?),
            ProbeScene::Sim => Box::new(SimScenes::Mdp),
            ProbeScene::SimTargetOnly => Box::new(SimScenes::MdpTargetOnly),
            ProbeScene::Reach => Box::new(SimScenes::Reach),
        })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SimScenes {
    /// First frames of the fully observable tasks.
    Mdp,
    /// The same with only the goal's objects (see `SimConfig::target_only`).
    MdpTargetOnly,
    /// The reaching scenes.
    Reach,
}

impl SimScenes {
    /// One scene's world, instruction and the index of the object it names.
    fn sample(&self, rng: &mut ChaCha8Rng, sim: &SimConfig) -> (World, String, usize) {
        if *self == SimScenes::Reach {
            let s = reach_scene(rng.random(), sim.max_step);
            return (s.world, s.instruction, s.target);
        }
        let tasks = Suite::Mdp.tasks();
        let task = tasks[rng.random_range(0..tasks.len())];
        let env = Env::new(&task, rng.random(), sim);
        let first = match env.goal() {
            Goal::Place { block, .. } => block,
            Goal::Press { button } => button,
            Goal::Lift { cup } => cup,
        };
        (env.world().clone(), env.instruction().to_string(), first)
    }
}

impl Scene for SimScenes {
    fn name(&self) -> &'static str {
        match self {
            SimScenes::Mdp => "sim",
            SimScenes::MdpTargetOnly => "sim-target-only",
            SimScenes::Reach => "reach",
        }
    }

    fn vocabulary(&self) -> Vec<&'static str> {
        avavla_sim::vocabulary()
    }

    fn colours(&self) -> Vec<(&'static str, [u8; 3])> {
        crate::ablation::sim_colours()
    }

    fn draw(&mut self, rng: &mut ChaCha8Rng, cfg: &VlaConfig, batch: usize) -> ProbeBatch {
        let sim = SimConfig {
            image_size: cfg.image_size,
            target_only: *self == SimScenes::MdpTargetOnly,
            ..SimConfig::default()
        };
        let mut observations = Vec::with_capacity(batch);
        let mut targets = Vec::with_capacity(batch);
        for _ in 0..batch {
            let (world, instruction, named) = self.sample(rng, &sim);
            let (obj, tip) = (world.objects[named].pos, world.gripper.pos);
            targets.push([(obj[0] - tip[0]) / SCALE, (obj[1] - tip[1]) / SCALE]);
            let o = observe_world(&world, &sim);
            observations.push(Observation {
                images: camera_images(&o),
                proprio: o.proprio.to_vec(),
                instruction,
            });
        }
        ProbeBatch {
            observations,
            targets,
            target_token: None,
        }
    }
}
