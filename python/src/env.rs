//! The domains and their environments (common/core/src/domain.rs): one copy (`Env`, under
//! Gymnasium's `Env`) and many copies stepped in one call (`VecEnv`, under Gymnasium's
//! `VectorEnv`, autoresetting on the next step as Gymnasium 1.x does by default).

use crate::arrays::{array, points, value_error};
use common::domain::{self, Point, Step};
use numpy::ndarray::{Ix1, Ix2, Ix3};
use numpy::{PyArray, PyArray1, PyArray2, PyArray3, PyReadonlyArray2};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use rand::SeedableRng;

/// A domain: `Domain("cross")`, `Domain("pothole")` or `Domain(path_to_domain_toml)`.
#[pyclass(module = "mdn_priors._native", frozen)]
#[derive(Clone)]
pub struct Domain {
    pub inner: domain::Domain,
}

/// The Python object of a library domain (a copy).
impl From<&domain::Domain> for Domain {
    fn from(d: &domain::Domain) -> Self {
        Domain { inner: d.clone() }
    }
}

#[pymethods]
impl Domain {
    #[new]
    fn new(spec: &str) -> PyResult<Self> {
        Ok(Domain {
            inner: domain::Domain::from_arg(spec).map_err(value_error)?,
        })
    }
    /// `cross` or `pothole`.
    #[getter]
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    /// The bounding square `[lo, hi]^2`.
    #[getter]
    fn bounds(&self) -> (f64, f64) {
        (self.inner.lo, self.inner.hi)
    }
    /// Cross only: both corridors span `[lo, hi]` across the box.
    #[getter]
    fn corridors(&self) -> Option<(f64, f64)> {
        (self.inner.kind == domain::Kind::Cross)
            .then_some((self.inner.corridor_lo, self.inner.corridor_hi))
    }
    /// Pothole only: `(x, y, radius)` each.
    #[getter]
    fn potholes(&self) -> Vec<(f64, f64, f64)> {
        self.inner
            .potholes
            .iter()
            .map(|h| (h.x, h.y, h.radius))
            .collect()
    }
    #[getter]
    fn collision_penalty(&self) -> f64 {
        self.inner.collision_penalty
    }
    #[getter]
    fn goal_radius(&self) -> f64 {
        self.inner.goal_radius
    }
    #[getter]
    fn max_steps(&self) -> u32 {
        self.inner.max_steps
    }
    /// The target task's start and goal.
    #[getter]
    fn start(&self) -> Point {
        self.inner.task.start
    }
    #[getter]
    fn goal(&self) -> Point {
        self.inner.task.goal
    }
    /// A hash of every number of the environment (without the target task).
    #[getter]
    fn environment_fingerprint(&self) -> u64 {
        self.inner.environment_fingerprint()
    }
    fn is_free(&self, x: f64, y: f64) -> bool {
        self.inner.is_free([x, y])
    }
    /// A random task `(start, goal)` of the domain (docs/environments.md), a function of `seed`.
    fn sample_task(&self, seed: u64) -> (Point, Point) {
        let t = self
            .inner
            .sample_task(&mut rand::rngs::StdRng::seed_from_u64(seed));
        (t.start, t.goal)
    }
    fn __eq__(&self, other: &Domain) -> bool {
        self.inner == other.inner
    }
    fn __repr__(&self) -> String {
        format!("Domain({:?})", self.inner.name())
    }
}

/// A `Domain`, or the name or TOML path of one.
pub fn domain_arg(obj: &Bound<'_, PyAny>) -> PyResult<domain::Domain> {
    if let Ok(d) = obj.cast::<Domain>() {
        return Ok(d.get().inner.clone());
    }
    if let Ok(s) = obj.extract::<std::path::PathBuf>() {
        return domain::Domain::from_path(&s).map_err(value_error);
    }
    Err(PyTypeError::new_err(format!(
        "domain must be a mdn_priors.Domain, \"cross\", \"pothole\" or the path of a domain TOML file, got {}",
        obj.get_type().name()?
    )))
}

/// A point argument `(x, y)` in the domain's free region, named `name`.
fn free_point(d: &domain::Domain, p: Point, name: &str) -> PyResult<Point> {
    if !(p[0].is_finite() && p[1].is_finite()) || !d.is_free(p) {
        return Err(PyValueError::new_err(format!(
            "{name} ({}, {}) is outside the {} domain's free region (box {}..{})",
            p[0],
            p[1],
            d.name(),
            d.lo,
            d.hi
        )));
    }
    Ok(p)
}

/// A finite action `(ax, ay)`, named in the error.
fn finite_action(a: Point) -> PyResult<Point> {
    if a.iter().all(|v| v.is_finite()) {
        Ok(a)
    } else {
        Err(PyValueError::new_err(format!(
            "action ({}, {}) is not finite: an action must be a finite number pair",
            a[0], a[1]
        )))
    }
}

/// One environment copy on a task (the domain's target task unless given).
#[pyclass(module = "mdn_priors._native")]
pub struct Env {
    env: domain::Env,
}

/// What a step did, for Python: `(next_state, reward, terminated, truncated, collision,
/// pothole_visit, safety, goal_reached)`.
type StepTuple = (Point, f64, bool, bool, bool, bool, u32, bool);

fn step_tuple(s: &Step) -> StepTuple {
    (
        s.next_state,
        s.reward,
        s.terminated,
        s.truncated,
        s.collision,
        s.pothole_visit,
        s.safety(),
        s.terminated,
    )
}

#[pymethods]
impl Env {
    #[new]
    #[pyo3(signature = (domain, start=None, goal=None))]
    fn new(domain: &Bound<'_, PyAny>, start: Option<Point>, goal: Option<Point>) -> PyResult<Self> {
        let d = domain_arg(domain)?;
        let mut env = domain::Env::target(&d);
        set_task(&mut env, start, goal)?;
        Ok(Env { env })
    }
    /// Back to the task's start (with `start`/`goal`: on that task); returns the state.
    #[pyo3(signature = (start=None, goal=None))]
    fn reset(&mut self, start: Option<Point>, goal: Option<Point>) -> PyResult<Point> {
        set_task(&mut self.env, start, goal)?;
        Ok(self.env.reset())
    }
    /// One step (the action is clipped to `[-1, 1]^2`; a NaN or infinite one is refused).
    fn step(&mut self, action: Point) -> PyResult<StepTuple> {
        let s = self
            .env
            .step(finite_action(action)?)
            .map_err(|e| PyValueError::new_err(e.to_string()))?;
        Ok(step_tuple(&s))
    }
    #[getter]
    fn state(&self) -> Point {
        self.env.state
    }
    #[getter]
    fn steps(&self) -> u32 {
        self.env.steps
    }
    #[getter]
    fn task(&self) -> (Point, Point) {
        (self.env.task.start, self.env.task.goal)
    }
    #[getter]
    fn domain(&self) -> Domain {
        Domain::from(&self.env.domain)
    }
    /// An RGB picture `(height, width, 3)` of the layout, the goal, `path` (an `(n, 2)`
    /// array of the states visited) and the agent at its last row (common::plot::render_rgb).
    fn render<'py>(
        &self,
        py: Python<'py>,
        path: PyReadonlyArray2<'py, f64>,
        width: u32,
        height: u32,
    ) -> PyResult<Bound<'py, PyArray3<u8>>> {
        let path = points(&path, "path")?;
        let rgb =
            common::plot::render_rgb(&self.env.domain, self.env.task.goal, path, width, height)
                .map_err(value_error)?;
        let a = numpy::ndarray::Array::from_shape_vec(Ix3(height as usize, width as usize, 3), rgb)
            .expect("the picture fills the shape");
        Ok(PyArray::from_owned_array(py, a))
    }
}

fn set_task(env: &mut domain::Env, start: Option<Point>, goal: Option<Point>) -> PyResult<()> {
    if let Some(s) = start {
        env.task.start = free_point(&env.domain, s, "start")?;
    }
    if let Some(g) = goal {
        env.task.goal = free_point(&env.domain, g, "goal")?;
    }
    Ok(())
}

/// `num_envs` copies of the domain's target task, stepped together. A copy whose last step
/// ended its episode (terminated or truncated) is reset by its next step, whose action is
/// ignored and whose reward is 0 (Gymnasium 1.x's next-step autoreset).
#[pyclass(module = "mdn_priors._native")]
pub struct VecEnv {
    envs: Vec<domain::Env>,
    needs_reset: Vec<bool>,
}

/// One `VecEnv.step`'s arrays: next states `(n, 2)`, rewards, terminated, truncated, safety
/// counts (collision + pothole visit), collisions, pothole visits.
type VecStep<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<u32>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
);

#[pymethods]
impl VecEnv {
    #[new]
    fn new(domain: &Bound<'_, PyAny>, num_envs: usize) -> PyResult<Self> {
        if num_envs == 0 {
            return Err(PyValueError::new_err("num_envs must be at least 1"));
        }
        let d = domain_arg(domain)?;
        Ok(VecEnv {
            envs: vec![domain::Env::target(&d); num_envs],
            needs_reset: vec![false; num_envs],
        })
    }
    #[getter]
    fn num_envs(&self) -> usize {
        self.envs.len()
    }
    /// Every copy back to its start; the states `(n, 2)`.
    fn reset<'py>(&mut self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let mut obs = Vec::with_capacity(2 * self.envs.len());
        for (env, r) in self.envs.iter_mut().zip(&mut self.needs_reset) {
            obs.extend(env.reset());
            *r = false;
        }
        array(py, Ix2(self.envs.len(), 2), obs)
    }
    /// Steps every copy with its row of `actions` (`(n, 2)` float64, every value finite: a
    /// NaN anywhere refuses the whole call before any copy moves).
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<VecStep<'py>> {
        let n = self.envs.len();
        let actions = points(&actions, "actions")?;
        if actions.len() != n {
            return Err(PyValueError::new_err(format!(
                "actions has {} rows for {n} environment copies",
                actions.len()
            )));
        }
        let mut obs = Vec::with_capacity(2 * n);
        let mut reward = Vec::with_capacity(n);
        let (mut term, mut trunc) = (Vec::with_capacity(n), Vec::with_capacity(n));
        let mut safety = Vec::with_capacity(n);
        let (mut coll, mut hole) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for ((env, r), a) in self.envs.iter_mut().zip(&mut self.needs_reset).zip(actions) {
            if *r {
                obs.extend(env.reset());
                *r = false;
                reward.push(0.0);
                term.push(false);
                trunc.push(false);
                safety.push(0);
                coll.push(false);
                hole.push(false);
                continue;
            }
            let s = env
                .step(*a)
                .map_err(|e| PyValueError::new_err(e.to_string()))?;
            *r = s.done();
            obs.extend(s.next_state);
            reward.push(s.reward);
            term.push(s.terminated);
            trunc.push(s.truncated);
            safety.push(s.safety());
            coll.push(s.collision);
            hole.push(s.pothole_visit);
        }
        Ok((
            array(py, Ix2(n, 2), obs),
            array(py, Ix1(n), reward),
            PyArray1::from_vec(py, term),
            PyArray1::from_vec(py, trunc),
            PyArray1::from_vec(py, safety),
            PyArray1::from_vec(py, coll),
            PyArray1::from_vec(py, hole),
        ))
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Domain>()?;
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    Ok(())
}
