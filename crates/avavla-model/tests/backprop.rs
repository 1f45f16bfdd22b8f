//! The backward pass of the vendored candle-core (vendor/README.md: a tensor's first
//! gradient is stored as it is, not added to zeros) against gradients worked out by hand:
//! paths that meet again, a tensor used twice by one op, first gradients that arrive as
//! strided views, and gradients that share storage while their parameters are updated.

use candle_core::{Device, Tensor, Var};

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn var(v: &[f32], shape: (usize, usize)) -> Var {
    Var::from_tensor(&Tensor::from_slice(v, shape, &Device::Cpu).unwrap()).unwrap()
}

#[test]
fn paths_that_meet_again_are_summed() {
    let a = var(&[1.0, -2.0, 3.0, 0.5], (2, 2));
    // y = sum(a + a) + sum(a * a) + sum(3 a): dy/da = 2 + 2a + 3.
    let t = a.as_tensor();
    let y = ((t + t).unwrap().sum_all().unwrap()
        + (t * t).unwrap().sum_all().unwrap()
        + (t * 3.0).unwrap().sum_all().unwrap())
    .unwrap();
    let g = y.backward().unwrap();
    let want: Vec<f32> = values(t).iter().map(|a| 5.0 + 2.0 * a).collect();
    assert_eq!(values(g.get(t).unwrap()), want);
}

#[test]
fn strided_first_gradients_are_stored_contiguous_and_right() {
    let a = var(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], (2, 3));
    let c = var(&[1.0, -1.0, 2.0, 0.0, 0.5, 3.0], (2, 3));
    // y = sum(a^T c) over (3, 3): dy/da[i][k] = sum_j c[i][j], dy/dc[i][j] = sum_k a[i][k].
    let y = a
        .as_tensor()
        .t()
        .unwrap()
        .matmul(c.as_tensor())
        .unwrap()
        .sum_all()
        .unwrap();
    let g = y.backward().unwrap();
    let (ga, gc) = (g.get(a.as_tensor()).unwrap(), g.get(c.as_tensor()).unwrap());
    assert!(ga.is_contiguous() && gc.is_contiguous());
    assert_eq!(values(ga), [2.0, 2.0, 2.0, 3.5, 3.5, 3.5]);
    assert_eq!(values(gc), [6.0, 6.0, 6.0, 15.0, 15.0, 15.0]);
}

#[test]
fn narrowed_and_concatenated_pieces_reach_their_rows() {
    let a = var(&[1.0, 2.0, 3.0, 4.0], (2, 2));
    let t = a.as_tensor();
    let rows = [
        t.narrow(0, 0, 1).unwrap(),
        (t.narrow(0, 1, 1).unwrap() * 3.0).unwrap(),
    ];
    let y = Tensor::cat(&rows, 0).unwrap().sum_all().unwrap();
    let g = y.backward().unwrap();
    assert_eq!(values(g.get(t).unwrap()), [1.0, 1.0, 3.0, 3.0]);
}

#[test]
fn gradients_that_share_storage_survive_a_parameter_update() {
    // Both inputs of an add receive the same gradient tensor; updating one parameter in
    // place (as the optimisers do, Var::set) must leave the other's gradient as it was.
    let a = var(&[1.0, 2.0], (1, 2));
    let b = var(&[3.0, 4.0], (1, 2));
    let y = (a.as_tensor() + b.as_tensor()).unwrap().sum_all().unwrap();
    let g = y.backward().unwrap();
    let (ga, gb) = (g.get(a.as_tensor()).unwrap(), g.get(b.as_tensor()).unwrap());
    a.set(&(a.as_tensor() - ga).unwrap()).unwrap();
    assert_eq!(values(a.as_tensor()), [0.0, 1.0]);
    assert_eq!(values(ga), [1.0, 1.0]);
    assert_eq!(values(gb), [1.0, 1.0]);
}
