// One control cycle of a batch of robots in native MuJoCo, as an XLA FFI custom call (CPU).
//
// The same step as native.Stepper.step, robot for robot and bit for bit, without Python or the GIL:
// each robot's float64 mjSTATE_FULLPHYSICS vector and warm start (kept by JAX as uint32 pairs) are set
// into an mjData of an mjBatch's thread pool (mjb_apply), with the float32 controls; one mj_step on the
// robot's perturbed model; the new state, the warm start recovered from the Euler update
// (qvel' = qvel + h qacc, eulerdamp off), and the sensordata and qpos as float32 come back.  A robot whose
// step goes non-finite or that MuJoCo resets (time != time + h) keeps its old values, and ok is false; a robot
// not active (one whose state the loop keeps frozen) is not stepped: it keeps its old values, and ok is true.
//
// Each robot's model is looked up by the bits of its (tilt, added mass); a new pair asks the Python
// resolver given to mjxb_context once (perturbation.native builds and keeps the model).  Nothing of a
// robot's physics lives here between calls.  Built at first use by mjx_biped/robot/native_ffi.py.

#include <cmath>
#include <cstdint>
#include <cstring>
#include <mutex>
#include <unordered_map>
#include <vector>

#include <mujoco/mjbatch.h>
#include <mujoco/mujoco.h>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// the model of one perturbation (tilt rad, added mass kg), or NULL if it cannot be made
typedef const mjModel* (*Resolver)(float tilt, float added_mass);

struct Context {
  const mjModel* m;  // the nominal model: the batches' layout
  int nthread;
  Resolver resolve;
  std::mutex mu;  // guards models and batches
  std::unordered_map<uint64_t, const mjModel*> models;
  std::vector<mjBatch*> batches;  // idle batches, taken by one call at a time
};

std::mutex contexts_mu;
std::vector<Context*> contexts;  // never freed: a handful per process

struct Args {
  const mjModel* const* models;
  const bool* active;
  const double* state;
  const double* warm;
  const float* ctrl;
  const float* sensordata;
  const float* qpos;
  double* state_out;
  double* warm_out;
  float* sensordata_out;
  float* qpos_out;
  bool* ok;
};

bool Finite(const double* x, int n) {
  for (int i = 0; i < n; i++) {
    if (!std::isfinite(x[i])) return false;
  }
  return true;
}

// robot i's old values as its new ones (a step that failed, ok false; or none asked for)
void Keep(const mjModel* m, const Args* a, int i, int nstate, bool ok = false) {
  std::memcpy(a->state_out + i * nstate, a->state + i * nstate, sizeof(double) * nstate);
  std::memcpy(a->warm_out + i * m->nv, a->warm + i * m->nv, sizeof(double) * m->nv);
  std::memcpy(a->sensordata_out + i * m->nsensordata, a->sensordata + i * m->nsensordata,
              sizeof(float) * m->nsensordata);
  std::memcpy(a->qpos_out + i * m->nq, a->qpos + i * m->nq, sizeof(float) * m->nq);
  a->ok[i] = ok;
}

// mjb_apply function: one mj_step of robot i, as mujoco.rollout steps it (one step, initial warm start)
void StepOne(const mjModel* /*batch's model*/, mjData* d, int i, void* arg) {
  const Args* a = static_cast<const Args*>(arg);
  const mjModel* m = a->models[i];
  const int nstate = mj_stateSize(m, mjSTATE_FULLPHYSICS), nv = m->nv, nq = m->nq;
  if (!a->active[i]) {
    Keep(m, a, i, nstate, /*ok=*/true);
    return;
  }
  const double* s = a->state + i * nstate;
  double* out = a->state_out + i * nstate;
  mju_zero(d->qfrc_applied, nv);
  mju_zero(d->xfrc_applied, 6 * m->nbody);
  for (int k = 0; k < m->neq; k++) d->eq_active[k] = m->eq_active0[k];
  mj_setState(m, d, s, mjSTATE_FULLPHYSICS);
  mju_copy(d->qacc_warmstart, a->warm + i * nv, nv);
  for (int k = 0; k < mjNWARNING; k++) d->warning[k].number = 0;
  for (int k = 0; k < m->nu; k++) d->ctrl[k] = static_cast<double>(a->ctrl[i * m->nu + k]);
  mj_step(m, d);
  mj_getState(m, d, out, mjSTATE_FULLPHYSICS);
  const double h = m->opt.timestep;
  if (!Finite(s, nstate) || !Finite(out, nstate) || out[0] != s[0] + h) {
    Keep(m, a, i, nstate);
    return;
  }
  const double* qvel = s + 1 + nq;
  for (int k = 0; k < nv; k++) a->warm_out[i * nv + k] = (out[1 + nq + k] - qvel[k]) / h;
  for (int k = 0; k < m->nsensordata; k++) {
    a->sensordata_out[i * m->nsensordata + k] = static_cast<float>(d->sensordata[k]);
  }
  for (int k = 0; k < nq; k++) a->qpos_out[i * nq + k] = static_cast<float>(out[1 + k]);
  a->ok[i] = true;
}

uint64_t Key(float tilt, float added_mass) {
  uint32_t t, w;
  std::memcpy(&t, &tilt, 4);
  std::memcpy(&w, &added_mass, 4);
  return (static_cast<uint64_t>(t) << 32) | w;
}

// each robot's model, built once per perturbation; false if the resolver gave none
bool Models(Context* c, const float* tilt, const float* mass, int n, std::vector<const mjModel*>* out) {
  std::lock_guard<std::mutex> lock(c->mu);
  for (int i = 0; i < n; i++) {
    auto [it, added] = c->models.try_emplace(Key(tilt[i], mass[i]), nullptr);
    if (added) it->second = c->resolve(tilt[i], mass[i]);
    if (!it->second) {
      c->models.erase(it);
      return false;
    }
    (*out)[i] = it->second;
  }
  return true;
}

// an idle batch of exactly n simulations (mjb_apply runs on all of them), made on first need
mjBatch* Take(Context* c, int n) {
  {
    std::lock_guard<std::mutex> lock(c->mu);
    for (size_t k = 0; k < c->batches.size(); k++) {
      if (mjb_nsim(c->batches[k]) == n) {
        mjBatch* b = c->batches[k];
        c->batches.erase(c->batches.begin() + k);
        return b;
      }
    }
  }
  mjBatchConfig config;
  mjb_defaultConfig(&config);
  config.nthread = c->nthread;
  config.persistent = 0;
  char error[256] = "";
  return mjb_makeBatch(c->m, n, &config, error, sizeof(error));
}

void Give(Context* c, mjBatch* b) {
  std::lock_guard<std::mutex> lock(c->mu);
  c->batches.push_back(b);
}

ffi::Error Step(int64_t context, ffi::Buffer<ffi::PRED> active, ffi::Buffer<ffi::F32> tilt, ffi::Buffer<ffi::F32> mass,
                ffi::Buffer<ffi::U32> state, ffi::Buffer<ffi::U32> warm, ffi::Buffer<ffi::F32> ctrl,
                ffi::Buffer<ffi::F32> sensordata, ffi::Buffer<ffi::F32> qpos, ffi::ResultBuffer<ffi::U32> state_out,
                ffi::ResultBuffer<ffi::U32> warm_out, ffi::ResultBuffer<ffi::F32> sensordata_out,
                ffi::ResultBuffer<ffi::F32> qpos_out, ffi::ResultBuffer<ffi::PRED> ok) {
  Context* c;
  {
    std::lock_guard<std::mutex> lock(contexts_mu);
    if (context < 0 || context >= static_cast<int64_t>(contexts.size())) {
      return ffi::Error::InvalidArgument("unknown native step context");
    }
    c = contexts[context];
  }
  const mjModel* m = c->m;
  const int n = static_cast<int>(tilt.element_count());
  const size_t nstate = mj_stateSize(m, mjSTATE_FULLPHYSICS);
  if (active.element_count() != n || mass.element_count() != n || state.element_count() != 2 * nstate * n ||
      warm.element_count() != 2 * static_cast<size_t>(m->nv) * n || ctrl.element_count() != m->nu * n ||
      sensordata.element_count() != m->nsensordata * n || qpos.element_count() != m->nq * n) {
    return ffi::Error::InvalidArgument("native step operands do not fit the model");
  }
  if (n == 0) return ffi::Error::Success();
  std::vector<const mjModel*> models(n);
  if (!Models(c, tilt.typed_data(), mass.typed_data(), n, &models)) {
    return ffi::Error::InvalidArgument("no native model for a robot's perturbation");
  }
  mjBatch* b = Take(c, n);
  if (!b) return ffi::Error::Internal("mjb_makeBatch failed");
  Args args = {models.data(),
               active.typed_data(),
               reinterpret_cast<const double*>(state.typed_data()),
               reinterpret_cast<const double*>(warm.typed_data()),
               ctrl.typed_data(),
               sensordata.typed_data(),
               qpos.typed_data(),
               reinterpret_cast<double*>(state_out->typed_data()),
               reinterpret_cast<double*>(warm_out->typed_data()),
               sensordata_out->typed_data(),
               qpos_out->typed_data(),
               ok->typed_data()};
  if (mjb_apply(b, nullptr, 0, StepOne, &args, /*save=*/0)) {
    const int* status = mjb_status(b);
    for (int i = 0; i < n; i++) {
      if (status[i]) Keep(models[i], &args, i, static_cast<int>(nstate));  // MuJoCo raised: as a reset
    }
  }
  Give(c, b);
  return ffi::Error::Success();
}

}  // namespace

// A context for the nominal model m (kept alive by the caller), nthread threads per batch, and the resolver
// of perturbed models (which must stay alive); returns its id, the custom call's context attribute.
extern "C" int64_t mjxb_context(const mjModel* m, int nthread, Resolver resolve) {
  std::lock_guard<std::mutex> lock(contexts_mu);
  Context* c = new Context;
  c->m = m;
  c->nthread = nthread;
  c->resolve = resolve;
  contexts.push_back(c);
  return static_cast<int64_t>(contexts.size()) - 1;
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(MjxbNativeStep, Step,
                              ffi::Ffi::Bind()
                                  .Attr<int64_t>("context")
                                  .Arg<ffi::Buffer<ffi::PRED>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::U32>>()
                                  .Arg<ffi::Buffer<ffi::U32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::U32>>()
                                  .Ret<ffi::Buffer<ffi::U32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::PRED>>());
