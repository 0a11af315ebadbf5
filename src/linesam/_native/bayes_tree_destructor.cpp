// A replacement for the destructor of gtsam::BayesTree<gtsam::ISAM2Clique>, loaded by
// linesam.bayes_tree_patch.enable() after a self-test in a child process (read the module's
// docstring first).
//
// GTSAM's destructor (PR #1441) avoids deep recursion by walking every clique below its roots
// breadth-first. ISAM2::recalculateIncremental destroys a temporary tree of the re-eliminated
// top after every update; the orphaned subtrees hang below that top, so the walk visits every
// clique of the whole tree, O(poses) per update, although it frees none of them (iSAM2 still
// holds them all). This version frees exactly the same cliques in the same way (iteratively, so
// a deep tree cannot overflow the stack) but descends only into a clique it holds the last
// reference to: a clique someone else still holds is not freed, so neither is anything below it.
//
// What it reads of GTSAM's objects (the layout of the gtsam 4.3.0 wheel, read off its
// disassembly; the self-test checks all of it at run time before the patch is enabled):
// * BayesTree: `nodes_` (a std::map<Key, shared_ptr<Clique>> with std::allocator) at offset 0
//   and `roots_` (a std::vector<shared_ptr<Clique>>) right after it;
// * a clique: its `children` vector at `children_offset` (0x78), and, for the probe only, its
//   `parent_` (a std::weak_ptr) right before it, as BayesTreeCliqueBase declares them.
//
// The probe (switched on only in the self-test's child process) walks each tree read-only
// before destroying it: every vector it reads must look like a vector of shared_ptrs and every
// child must name its parent. It records the cliques it reached and the size of `nodes_`, which
// the self-test compares with GTSAM's own counts; a tree that fails it is leaked, not touched.
#include <atomic>
#include <cstddef>
#include <cstdint>
#include <iterator>
#include <map>
#include <memory>
#include <vector>

namespace {

struct Clique;  // gtsam::ISAM2Clique, opaque: only its `children` (and `parent_`) are read
using CliquePtr = std::shared_ptr<Clique>;
using Nodes = std::map<unsigned long, CliquePtr>;
using Cliques = std::vector<CliquePtr>;

constexpr std::size_t kRootsOffset = sizeof(Nodes);
static_assert(kRootsOffset == 0x30, "std::map is not the layout the gtsam 4.3.0 wheel was built with");
constexpr std::size_t kDefaultChildrenOffset = 0x78;

// the shapes the probe reads: libstdc++'s std::vector (three pointers), std::shared_ptr and
// std::weak_ptr (the object, then the control block)
struct VectorView { const char* begin; const char* end; const char* capacity; };
struct PointerView { const char* object; const void* control; };
static_assert(sizeof(VectorView) == sizeof(Cliques), "std::vector is not three pointers");
static_assert(sizeof(PointerView) == sizeof(CliquePtr), "std::shared_ptr is not two pointers");
static_assert(sizeof(PointerView) == sizeof(std::weak_ptr<Clique>), "std::weak_ptr is not two pointers");

std::size_t children_offset = kDefaultChildrenOffset;  // set (if at all) before gtsam is loaded
bool probing = false;

enum Counter { kCalls, kVisits, kFrees, kProbeFailures, kProbedCliques, kProbedNodes, kCounters };
std::atomic<unsigned long> counters[kCounters];

void bump(Counter c, unsigned long by = 1) { counters[c].fetch_add(by, std::memory_order_relaxed); }

template <class T>
T& member(const void* base, std::size_t offset) {
  return *reinterpret_cast<T*>(const_cast<char*>(static_cast<const char*>(base)) + offset);
}

bool aligned(const void* p) { return reinterpret_cast<std::uintptr_t>(p) % alignof(void*) == 0; }

// A vector of shared_ptrs: ordered pointers, whole elements, not absurdly long.
bool looks_like_cliques(const VectorView& v) {
  if (v.begin == nullptr) return v.end == nullptr && v.capacity == nullptr;
  if (!aligned(v.begin) || v.begin > v.end || v.end > v.capacity) return false;
  const std::size_t used = v.end - v.begin, reserved = v.capacity - v.begin;
  return used % sizeof(PointerView) == 0 && reserved % sizeof(PointerView) == 0 &&
         reserved / sizeof(PointerView) < (1ul << 24);
}

// The read-only walk described at the top; false at the first thing that does not fit.
bool probe(const void* tree) {
  constexpr unsigned long kMaxCliques = 1ul << 24;  // more than this: a cycle, i.e. a misread
  if (children_offset < sizeof(PointerView) || children_offset % alignof(void*) != 0) return false;
  const VectorView& roots = member<VectorView>(tree, kRootsOffset);
  if (!looks_like_cliques(roots)) return false;
  std::vector<const char*> stack;
  for (const char* p = roots.begin; p != roots.end; p += sizeof(PointerView)) {
    const PointerView& root = *reinterpret_cast<const PointerView*>(p);
    if (root.object == nullptr || root.control == nullptr || !aligned(root.object)) return false;
    stack.push_back(root.object);
  }
  unsigned long reached = 0;
  while (!stack.empty()) {
    const char* clique = stack.back();
    stack.pop_back();
    if (++reached > kMaxCliques) return false;
    const VectorView& children = member<VectorView>(clique, children_offset);
    if (!looks_like_cliques(children)) return false;
    for (const char* p = children.begin; p != children.end; p += sizeof(PointerView)) {
      const PointerView& child = *reinterpret_cast<const PointerView*>(p);
      if (child.object == nullptr || child.control == nullptr || !aligned(child.object))
        return false;
      const PointerView& parent =
          member<PointerView>(child.object, children_offset - sizeof(PointerView));
      if (parent.object != clique) return false;
      stack.push_back(child.object);
    }
  }
  counters[kProbedCliques].store(reached, std::memory_order_relaxed);
  counters[kProbedNodes].store(static_cast<const Nodes*>(tree)->size(), std::memory_order_relaxed);
  return true;
}

void destroy(void* tree) {
  bump(kCalls);
  if (probing && !probe(tree)) {
    bump(kProbeFailures);
    return;  // leaked: only the self-test's child probes, and it reports the failure and exits
  }
  Nodes* nodes = static_cast<Nodes*>(tree);
  Cliques& roots = member<Cliques>(tree, kRootsOffset);
  nodes->clear();  // drop the tree's own second reference to every clique first, as GTSAM does
  Cliques stack(std::make_move_iterator(roots.begin()), std::make_move_iterator(roots.end()));
  roots.clear();
  unsigned long visited = 0, freed = 0;
  while (!stack.empty()) {
    CliquePtr clique = std::move(stack.back());
    stack.pop_back();
    ++visited;
    if (clique.use_count() == 1) {  // freed when `clique` goes: take its children first
      ++freed;
      for (CliquePtr& child : member<Cliques>(clique.get(), children_offset))
        stack.push_back(std::move(child));
    }
  }
  bump(kVisits, visited);
  bump(kFrees, freed);
  roots.~Cliques();  // the members' destructors, which the replaced destructor ran too
  nodes->~Nodes();
}

}  // namespace

#define EXPORT extern "C" __attribute__((visibility("default")))
// The base-object (D2) and complete-object (D1) destructors share one address in libgtsam.
EXPORT void bayes_tree_destructor_d2(void*) __asm__("_ZN5gtsam9BayesTreeINS_11ISAM2CliqueEED2Ev");
EXPORT void bayes_tree_destructor_d1(void*) __asm__("_ZN5gtsam9BayesTreeINS_11ISAM2CliqueEED1Ev");
EXPORT void bayes_tree_destructor_d2(void* tree) { destroy(tree); }
EXPORT void bayes_tree_destructor_d1(void* tree) { destroy(tree); }

// Counters since the library was loaded: destructor calls, cliques visited, cliques freed;
// trees the probe rejected; cliques reached and `nodes_` entries of the last tree it accepted.
EXPORT unsigned long linesam_bayes_tree_calls() { return counters[kCalls]; }
EXPORT unsigned long linesam_bayes_tree_visits() { return counters[kVisits]; }
EXPORT unsigned long linesam_bayes_tree_frees() { return counters[kFrees]; }
EXPORT unsigned long linesam_bayes_tree_probe_failures() { return counters[kProbeFailures]; }
EXPORT unsigned long linesam_bayes_tree_probed_cliques() { return counters[kProbedCliques]; }
EXPORT unsigned long linesam_bayes_tree_probed_nodes() { return counters[kProbedNodes]; }

// Run-time settings, to be made before libgtsam is loaded (the self-test and its hook use them).
EXPORT unsigned long linesam_bayes_tree_children_offset() { return children_offset; }
EXPORT void linesam_bayes_tree_set_children_offset(unsigned long offset) { children_offset = offset; }
EXPORT void linesam_bayes_tree_set_probe(int on) { probing = on != 0; }
