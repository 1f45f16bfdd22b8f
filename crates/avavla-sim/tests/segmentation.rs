//! The simulator's segmentation (what each pixel shows) agrees with its images, and the
//! task-relevant patches are the goal's objects, the cues and the gripper.

use avavla_sim::render::{build_scene, render, render_labels, Camera, Label, MASK_THIRD};
use avavla_sim::{task_by_name, Env, SimConfig, Suite};

/// Every colour the scenery (table top and front, the gripper's shadow, the background)
/// can take in an unfiltered render.
fn scenery_colours(env: &Env, n: usize) -> Vec<[u8; 3]> {
    let mut world = env.world().clone();
    world.objects.clear();
    world.gripper.held = None;
    // The gripper far above the table: only its shadow stays in view of the table.
    world.gripper.pos[2] = 5.0;
    let img = render(
        &build_scene(&world),
        &Camera::third_person(),
        MASK_THIRD,
        n,
        1,
    );
    let mut colours: Vec<[u8; 3]> = img.chunks(3).map(|p| [p[0], p[1], p[2]]).collect();
    colours.sort_unstable();
    colours.dedup();
    colours
}

#[test]
fn labels_follow_the_rendered_pixels() {
    let n = 64;
    for task in Suite::Mdp.tasks().iter().chain(&Suite::Memory.tasks()) {
        let env = Env::new(task, 3, &SimConfig::default());
        let scenery = scenery_colours(&env, n);
        let scene = build_scene(env.world());
        let cam = Camera::third_person();
        let img = render(&scene, &cam, MASK_THIRD, n, 1);
        let labels = render_labels(&scene, &cam, MASK_THIRD, n);
        let mut seen = vec![0usize; env.world().objects.len()];
        for (p, label) in labels.iter().enumerate() {
            let rgb = [img[3 * p], img[3 * p + 1], img[3 * p + 2]];
            match label {
                Label::Scenery => assert!(
                    scenery.contains(&rgb),
                    "{}: pixel {p} labelled scenery shows {rgb:?}",
                    task.name
                ),
                Label::Object(i) => seen[*i] += 1,
                Label::Gripper => {}
            }
        }
        for (i, count) in seen.iter().enumerate() {
            assert!(*count > 0, "{}: object {i} has no pixels", task.name);
        }
    }
}

#[test]
fn relevant_patches_are_the_goal_the_cues_and_the_gripper() {
    let cfg = SimConfig::default();
    let only = SimConfig {
        target_only: true,
        ..cfg.clone()
    };
    for name in ["lift_cup", "press_button", "pick_place"] {
        let task = task_by_name(name).unwrap();
        for seed in 0..4 {
            let full = Env::new(&task, seed, &cfg).relevant_patches(4);
            let target = Env::new(&task, seed, &only).relevant_patches(4);
            assert_eq!(full.len(), 2);
            // The same layout without the distractors: distractors add no relevant
            // patch (they may hide part of the goal).
            for (f, t) in full.iter().zip(&target) {
                assert_eq!(f.len(), 16);
                assert!(f.iter().zip(t).all(|(f, t)| !f || *t), "{name} seed {seed}");
            }
            let third = full[0].iter().filter(|&&r| r).count();
            assert!(
                (1..16).contains(&third),
                "{name} seed {seed}: {third} relevant patches of 16"
            );
        }
    }
    // Distractors are not relevant: some patch shows an object and is not relevant.
    let env = Env::new(&task_by_name("press_button").unwrap(), 1, &cfg);
    let scene = build_scene(env.world());
    let n = 64;
    let labels = render_labels(&scene, &Camera::third_person(), MASK_THIRD, n);
    let mut shows_object = [false; 16];
    for (p, l) in labels.iter().enumerate() {
        if matches!(l, Label::Object(_)) {
            shows_object[(p / n) * 4 / n * 4 + (p % n) * 4 / n] = true;
        }
    }
    let relevant = &env.relevant_patches(4)[0];
    assert!(shows_object.iter().zip(relevant).any(|(o, r)| *o && !r));
    // A cue counts: color_match's lamp is not a button, so it is relevant.
    let env = Env::new(&task_by_name("color_match").unwrap(), 2, &cfg);
    let lamp = env.world().objects.len() - 1;
    let labels = render_labels(&build_scene(env.world()), &Camera::third_person(), 1, n);
    let lamp_patch = labels
        .iter()
        .position(|l| *l == Label::Object(lamp))
        .map(|p| (p / n) * 4 / n * 4 + (p % n) * 4 / n)
        .expect("the lamp is in view");
    assert!(env.relevant_patches(4)[0][lamp_patch]);
}
