// A replacement for the destructor of gtsam::BayesTree<gtsam::ISAM2Clique> in the gtsam 4.3.0
// wheel, loaded by linesam.bayes_tree_patch (read its docstring first).
//
// GTSAM's destructor (PR #1441) avoids deep recursion by walking every clique below its roots
// breadth-first. ISAM2::recalculateIncremental destroys a temporary tree of the re-eliminated
// top after every update; the orphaned subtrees hang below that top, so the walk visits every
// clique of the whole tree, O(poses) per update, although it frees none of them (iSAM2 still
// holds them all). This version frees exactly the same cliques in the same way (iteratively, so
// a deep tree cannot overflow the stack) but descends only into a clique it holds the last
// reference to: a clique someone else still holds is not freed, so neither is anything below it.
//
// The layout is that of the gtsam 4.3.0 wheel (read off its disassembly): BayesTree holds
// `nodes_` (a std::map<Key, shared_ptr<Clique>> with std::allocator) at offset 0 and `roots_`
// (a std::vector<shared_ptr<Clique>>) right after it; a clique's `children` vector is at
// kChildrenOffset. The Python loader only loads this library next to a libgtsam whose SHA-256 it
// knows, and before gtsam is imported, so that libgtsam's calls bind to these symbols.
#include <cstddef>
#include <iterator>
#include <map>
#include <memory>
#include <vector>

namespace {

struct Clique;  // gtsam::ISAM2Clique, opaque: only its `children` vector is touched
using CliquePtr = std::shared_ptr<Clique>;
using Nodes = std::map<unsigned long, CliquePtr>;
using Cliques = std::vector<CliquePtr>;

constexpr std::size_t kRootsOffset = sizeof(Nodes);
constexpr std::size_t kChildrenOffset = 0x78;
static_assert(kRootsOffset == 0x30, "std::map is not the layout the gtsam 4.3.0 wheel was built with");

unsigned long calls = 0, visits = 0, frees = 0;

Cliques& cliques_at(void* base, std::size_t offset) {
  return *reinterpret_cast<Cliques*>(static_cast<char*>(base) + offset);
}

void destroy(void* tree) {
  ++calls;
  Nodes* nodes = static_cast<Nodes*>(tree);
  Cliques& roots = cliques_at(tree, kRootsOffset);
  nodes->clear();  // drop the tree's own second reference to every clique first, as GTSAM does
  Cliques stack(std::make_move_iterator(roots.begin()), std::make_move_iterator(roots.end()));
  roots.clear();
  while (!stack.empty()) {
    CliquePtr clique = std::move(stack.back());
    stack.pop_back();
    ++visits;
    if (clique.use_count() == 1) {  // freed when `clique` goes: take its children first
      ++frees;
      for (CliquePtr& child : cliques_at(clique.get(), kChildrenOffset))
        stack.push_back(std::move(child));
    }
  }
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

// Counters since the library was loaded: destructor calls, cliques visited, cliques freed.
EXPORT unsigned long linesam_bayes_tree_calls() { return calls; }
EXPORT unsigned long linesam_bayes_tree_visits() { return visits; }
EXPORT unsigned long linesam_bayes_tree_frees() { return frees; }
